"""Several robots in one model: an :class:`Embodiment` per robot, their stems and a shared trunk.

RPT's model already holds a stem per modality: a linear encoder, a linear head, a mask token
and input statistics for each camera, the state and the action. Across robots,

- the **trunk** (the Transformer blocks, their final norm) and the **positional embeddings**
  are shared by every robot;
- a **camera** stem (its linear encoder and head) is keyed by the camera's name, shared by
  every robot that has a camera of that name (the latents all come from one frozen encoder);
- the **state** and **action** stems (encoders, heads), the mask tokens and the input
  statistics are each robot's own, so their sizes are the robot's.

:class:`MultiEmbodimentTransformer` holds one :class:`~rpt_torchrl.models.SensorimotorTransformer`
*view* per robot, built on those shared modules: a robot's forward pass is exactly the
single-robot model's, and a robot's view is a complete single-robot model (fine-tuning and
evaluation take it as it is). A robot's missing cameras or modalities are simply absent from
its view. :func:`transfer_stems` builds the model for one robot from a pre-trained model,
with fresh stems where the pre-training never saw what the robot has.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from rpt_torchrl.models.config import RPTConfig
from rpt_torchrl.models.sensorimotor import SensorimotorTransformer

__all__ = ["Embodiment", "MultiEmbodimentTransformer", "embodiment_config", "embodiment_name", "transfer_stems"]

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def embodiment_name(robot: str | None) -> str:
    """A module-safe name for a robot as ``meta.json`` records it (``None``: ``"robot"``).

    Examples:
        >>> embodiment_name("franka_panda (rpt_torchrl/envs/assets/franka.xml)")
        'franka_panda'
        >>> embodiment_name("ALOHA 2"), embodiment_name(None)
        ('aloha_2', 'robot')
    """
    if not robot:
        return "robot"
    text = robot.split(" (")[0]
    slug = re.sub(r"[^0-9A-Za-z]+", "_", text).strip("_").lower() or "robot"
    return slug if not slug[0].isdigit() else f"robot_{slug}"


@dataclasses.dataclass(frozen=True)
class Embodiment:
    """One robot as the model sees it: its cameras (in token order) and its state and action sizes.

    Read from a dataset's ``meta.json`` (``robot``, ``cameras``) and its stored steps (the sizes)
    by :func:`~rpt_torchrl.data.encoded.load_embodiments`; recorded in checkpoints.

    Attributes:
        name: the stems' name in the model (letters, digits, underscores).
        cameras: camera names, in the order of the latent tokens.
        state_dim: proprioception size.
        action_dim: action size.
        robot: the robot as ``meta.json`` records it (``None``: not recorded).

    Examples:
        >>> aloha = Embodiment("aloha", cameras=("top", "left_wrist"), state_dim=14, action_dim=14)
        >>> aloha.config(RPTConfig(latent_dim=32)).modalities
        ('top', 'left_wrist', 'state', 'action')
        >>> Embodiment("two arms", cameras=("top",), state_dim=14, action_dim=14)
        Traceback (most recent call last):
        ...
        ValueError: embodiment name 'two arms' must be letters, digits and underscores (not starting with a digit): use embodiment_name(robot).
    """

    name: str
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    robot: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise ValueError(f"embodiment name {self.name!r} must be letters, digits and underscores (not starting "
                             "with a digit): use embodiment_name(robot).")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"embodiment {self.name!r}: cameras must be distinct names, at least one; "
                             f"got {self.cameras}.")
        for field in ("state_dim", "action_dim"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"embodiment {self.name!r}: {field} must be a positive int; got {value!r}.")

    def config(self, base: RPTConfig) -> RPTConfig:
        """``base`` (the shared trunk's settings) with this robot's cameras and sizes."""
        return base.replace(cameras=self.cameras, state_dim=self.state_dim, action_dim=self.action_dim)

    def sizes(self) -> tuple[int, int]:
        return self.state_dim, self.action_dim

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (checkpoints record one per robot)."""
        return {"name": self.name, "robot": self.robot, "cameras": list(self.cameras),
                "state_dim": self.state_dim, "action_dim": self.action_dim}

    @classmethod
    def from_dict(cls, fields: Mapping[str, Any]) -> Embodiment:
        return cls(name=fields["name"], cameras=tuple(fields["cameras"]), state_dim=int(fields["state_dim"]),
                   action_dim=int(fields["action_dim"]), robot=fields.get("robot"))

    @classmethod
    def of_config(cls, config: RPTConfig, *, name: str = "robot", robot: str | None = None) -> Embodiment:
        """The embodiment a single-robot :class:`RPTConfig` describes (checkpoints that record none)."""
        return cls(name=name, cameras=tuple(config.cameras), state_dim=config.state_dim,
                   action_dim=config.action_dim, robot=robot)


def embodiment_config(config: RPTConfig, embodiment: Embodiment) -> RPTConfig:
    """``config`` with the data's cameras and sizes: what a single-robot model is built from.

    Cameras named in ``config`` (anything but the default ``hand, left, right``) are kept when
    there are as many as the data has; otherwise the data's names are taken. The state and
    action sizes are the data's; a size set in ``config`` that differs from the data's is an error.

    Examples:
        >>> aloha = Embodiment("aloha", cameras=("top", "left_wrist"), state_dim=14, action_dim=14)
        >>> embodiment_config(RPTConfig(latent_dim=8), aloha).state_dim
        14
        >>> embodiment_config(RPTConfig(latent_dim=8, cameras=("top",)), aloha)
        Traceback (most recent call last):
        ...
        ValueError: the data has 2 cameras per step ('top', 'left_wrist'), model_config.cameras=('top',): give one camera name per latent token.
    """
    default = RPTConfig()
    cameras = embodiment.cameras
    if tuple(config.cameras) != default.cameras:  # named by the user
        if len(config.cameras) != len(embodiment.cameras):
            raise ValueError(f"the data has {len(embodiment.cameras)} cameras per step {embodiment.cameras}, "
                             f"model_config.cameras={config.cameras}: give one camera name per latent token.")
        cameras = config.cameras
    for field, have in (("state_dim", embodiment.state_dim), ("action_dim", embodiment.action_dim)):
        asked = getattr(config, field)
        if asked not in (getattr(default, field), have):
            raise ValueError(f"model_config.{field}={asked} but the data's {field[:-4]} has {have} dims: leave "
                             f"{field} unset (it is read from the data).")
    return config.replace(cameras=cameras, state_dim=embodiment.state_dim, action_dim=embodiment.action_dim)


class MultiEmbodimentTransformer(nn.Module):
    """One sensorimotor Transformer per robot on a shared trunk (pure ``nn.Module``).

    ``views[name]`` is robot ``name``'s :class:`~rpt_torchrl.models.SensorimotorTransformer`:
    its trunk and positional embeddings are the first robot's (the same modules), its camera
    encoders and heads are those of the first robot with a camera of that name, and its state and
    action stems, mask tokens and statistics are its own. The views are built in the order given,
    each as the single-robot model would be, so the first robot's initial weights are those of a
    single-robot model built from the same seed.

    ``state_dict()`` holds each view's complete single-robot state dict under ``views.<name>.``
    (shared tensors appear under every view that uses them; ``torch.save`` stores them once).

    Args:
        config: the shared settings (``latent_dim`` set; its cameras and sizes are unused).
        embodiments: the robots, at least one, with distinct names.

    Examples:
        >>> cfg = RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> net = MultiEmbodimentTransformer(cfg, [
        ...     Embodiment("franka", cameras=("hand", "left", "right"), state_dim=8, action_dim=8),
        ...     Embodiment("aloha", cameras=("top", "hand"), state_dim=14, action_dim=14)])
        >>> net.views["aloha"].trunk is net.views["franka"].trunk
        True
        >>> net.views["aloha"].tokenizer.encoders["hand"] is net.views["franka"].tokenizer.encoders["hand"]
        True
        >>> mask = torch.zeros(2, 4, 4, dtype=torch.bool)
        >>> preds, targets = net("aloha", torch.randn(2, 4, 2, 8), torch.randn(2, 4, 14), torch.randn(2, 4, 14), mask)
        >>> [p.shape[-1] for p in preds]  # top, hand, state, action
        [8, 8, 14, 14]
    """

    def __init__(self, config: RPTConfig, embodiments: Sequence[Embodiment]) -> None:
        super().__init__()
        embodiments = list(embodiments)
        names = [e.name for e in embodiments]
        if not embodiments or len(set(names)) != len(names):
            raise ValueError(f"embodiments must be at least one, with distinct names; got {names}.")
        self.config = config
        self.embodiments: dict[str, Embodiment] = {e.name: e for e in embodiments}
        self.views = nn.ModuleDict()
        cameras: dict[str, tuple[nn.Module, nn.Module]] = {}
        for embodiment in embodiments:
            view = SensorimotorTransformer(embodiment.config(config))
            if self.views:
                first = next(iter(self.views.values()))
                view.trunk = first.trunk
                view.tokenizer.pos_embed = first.tokenizer.pos_embed
            for cam in embodiment.cameras:
                if cam in cameras:
                    view.tokenizer.encoders[cam], view.heads[cam] = cameras[cam]
                else:
                    cameras[cam] = (view.tokenizer.encoders[cam], view.heads[cam])
            self.views[embodiment.name] = view

    @property
    def trunk(self) -> nn.Module:
        """The shared Transformer trunk."""
        return next(iter(self.views.values())).trunk

    def view(self, name: str) -> SensorimotorTransformer:
        """Robot ``name``'s single-robot model (sharing this model's modules)."""
        if name not in self.views:
            raise KeyError(f"no embodiment {name!r} in this model; it has {list(self.views)}.")
        return self.views[name]

    def forward(self, name: str, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor,
                mask: torch.Tensor | None) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Robot ``name``'s predictions and targets (:meth:`SensorimotorTransformer.forward`)."""
        return self.view(name)(latent, state, action, mask)


def _rows(state: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def transfer_stems(target: SensorimotorTransformer, sources: Mapping[str, Mapping[str, torch.Tensor]],
                   embodiments: Mapping[str, Embodiment], *, same_robot: str | None) -> dict[str, list[str]]:
    """Loads into ``target`` (one robot's fresh model) every stem a pre-trained model has for it.

    Always the trunk and the positional embeddings; each of ``target``'s cameras from
    ``same_robot``'s view when it has that camera, else from the first view that has it (its
    encoder, head and mask token); with ``same_robot``, its state and action stems and its input
    statistics. What no view has keeps ``target``'s fresh initialisation (and the statistics
    ``target`` was given).

    Args:
        target: the model to fill, built for the robot's cameras and sizes.
        sources: each pre-trained view's state dict (a single-robot state dict), by embodiment name.
        embodiments: the pre-trained embodiments, by name (their cameras give the mask-token rows).

    Keyword Args:
        same_robot: the name of ``target``'s robot among ``sources`` (its sizes must be
            ``target``'s), or ``None`` for a robot the pre-training never saw.

    Returns:
        ``{"loaded": [...], "fresh": [...]}``: stems as ``trunk``, ``positions``, ``camera:NAME``,
        ``state``, ``action``, ``statistics``.

    Examples:
        >>> cfg = RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> franka = Embodiment("franka", cameras=("hand", "left"), state_dim=8, action_dim=8)
        >>> pre = MultiEmbodimentTransformer(cfg, [franka])
        >>> new = SensorimotorTransformer(cfg.replace(cameras=("hand", "top"), state_dim=14, action_dim=14))
        >>> transfer_stems(new, {"franka": pre.views["franka"].state_dict()}, {"franka": franka}, same_robot=None)
        {'loaded': ['trunk', 'positions', 'camera:hand'], 'fresh': ['camera:top', 'state', 'action', 'statistics']}
    """
    if not sources:
        raise ValueError("transfer_stems needs at least one pre-trained view.")
    state = target.state_dict()
    order = list(sources)
    first = sources[order[0]]
    loaded, fresh = ["trunk", "positions"], []
    state.update({f"trunk.{k}": v for k, v in _rows(first, "trunk.").items()})
    state["tokenizer.pos_embed"] = first["tokenizer.pos_embed"]
    mask = state["tokenizer.mask_token"].clone()
    cameras = target.config.cameras
    for index, cam in enumerate(cameras):
        owners = ([same_robot] if same_robot is not None and cam in embodiments[same_robot].cameras else []) + \
            [name for name in order if cam in embodiments[name].cameras]
        if not owners:
            fresh.append(f"camera:{cam}")
            continue
        owner, source = owners[0], sources[owners[0]]
        for part in (f"tokenizer.encoders.{cam}.", f"heads.{cam}."):
            state.update({part + k: v for k, v in _rows(source, part).items()})
        mask[index] = source["tokenizer.mask_token"][embodiments[owner].cameras.index(cam)]
        loaded.append(f"camera:{cam}")
    if same_robot is not None:
        source = sources[same_robot]
        for offset, name in ((-2, "state"), (-1, "action")):
            for part in (f"tokenizer.encoders.{name}.", f"heads.{name}."):
                state.update({part + k: v for k, v in _rows(source, part).items()})
            mask[offset] = source["tokenizer.mask_token"][offset]
            loaded.append(name)
        for norm in ("latent_norm", "state_norm", "action_norm"):
            state.update({f"tokenizer.{norm}.{k}": v for k, v in _rows(source, f"tokenizer.{norm}.").items()})
        loaded.append("statistics")
    else:
        fresh += ["state", "action", "statistics"]
    state["tokenizer.mask_token"] = mask
    target.load_state_dict(state)
    return {"loaded": loaded, "fresh": fresh}
