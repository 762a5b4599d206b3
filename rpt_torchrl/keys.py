"""The TensorDict keys and dimensions shared by every piece of rpt_torchrl.

One source of truth: components take their keys as arguments and default to these. The
observation, action and chunk keys are TorchRL's VLA schema (:mod:`torchrl.data.vla`), so
our datasets and policies speak the layout TorchRL's VLA transforms, policies and losses
default to; the keys RPT adds (latents, episode ids, the context window) are ours.

Examples:
    >>> from torchrl.data.vla import ACTION_CHUNK_KEY
    >>> CHUNK_KEY is ACTION_CHUNK_KEY, image_key("hand")
    (True, ('observation', 'image', 'hand'))
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase
    from tensordict.utils import NestedKey

from torchrl.data.vla.schema import ACTION_CHUNK_KEY as CHUNK_KEY
from torchrl.data.vla.schema import ACTION_IS_PAD_KEY, ACTION_KEY, IMAGE_KEY, STATE_KEY
from torchrl.data.vla.schema import OBSERVATION_KEY as OBSERVATION

__all__ = [
    "ACTION_DIM", "ACTION_IS_PAD_KEY", "ACTION_KEY", "CAMERAS", "CHUNK_KEY", "CONTEXT", "CONTEXT_ACTION_KEY",
    "CONTEXT_LATENT_KEY", "CONTEXT_STATE_KEY", "CONTEXT_VALID_KEY", "CONTROL_HZ", "EPISODE_KEY", "IMAGE_KEY",
    "LATENT_KEY", "OBSERVATION", "PRIVILEGED", "RENDERED_KEY", "STATE_DIM", "STATE_KEY", "SUCCESS_KEY", "image_key", "read_keys",
]

CAMERAS: tuple[str, ...] = ("hand", "left", "right")
"""Camera names, in the fixed order used for latent tokens."""

STATE_DIM = 8
"""7 joint positions + gripper opening (m)."""
ACTION_DIM = 8
"""7 absolute target joint positions (rad) + gripper opening command (m), at 10 Hz."""
CONTROL_HZ = 10

# IMAGE_KEY is the schema's key, in its per-camera form: a sub-tensordict {camera: uint8 [*B, H, W, 3]}
# (channels last, as MuJoCo renders and as stored on disk), not the schema's [*B, C, H, W] tensor.
LATENT_KEY = (OBSERVATION, "latent")
"""Frozen-encoder tokens ``[*B, n_cams, D]``; not in the VLA schema (it has no latent observation)."""
RENDERED_KEY = (OBSERVATION, "rendered")
"""bool ``[*B, 1]``: whether this step's camera frames were rendered; present only in an env built with a
:class:`~rpt_torchrl.envs.frames.FrameSchedule`, whose unread steps hold zero frames (and zero latents)."""
EPISODE_KEY = "episode"
"""The :class:`~rpt_torchrl.data.EpisodeSeeder` id; ours: the schema has no episode id."""
SUCCESS_KEY = "success"
PRIVILEGED = "privileged"
"""Simulator poses for the scripted expert; never seen by a policy."""


CONTEXT = "context"
"""Root of the context window the actor reads: ``(CONTEXT, "latent"|"state"|"action"|"valid")``,
each ``[*B, T, …]`` with ``T`` past steps ending at the current one."""
CONTEXT_LATENT_KEY = (CONTEXT, "latent")
CONTEXT_STATE_KEY = (CONTEXT, "state")
CONTEXT_ACTION_KEY = (CONTEXT, "action")
CONTEXT_VALID_KEY = (CONTEXT, "valid")


def image_key(camera: str) -> tuple[str, str, str]:
    """The key of one camera's image, e.g. ``("observation", "image", "hand")``."""
    return (*IMAGE_KEY, camera)


def read_keys(tensordict: TensorDictBase, keys: Sequence[NestedKey], *, owner: str, fix: str) -> list[torch.Tensor]:
    """The entries at ``keys``; a missing one raises a ``KeyError`` that names it and says what to do.

    ``tensordict.get`` answers ``None`` for a missing key, which would fail later as an
    ``AttributeError`` far from the cause.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"context": {"latent": torch.zeros(2)}}, [])
        >>> read_keys(td, [("context", "state")], owner="MyActor", fix="add it")
        Traceback (most recent call last):
        ...
        KeyError: "MyActor reads ('context', 'state'), which the input lacks: add it."
    """
    values = []
    for key in keys:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{owner} reads {key!r}, which the input lacks: {fix}.")
        values.append(value)
    return values
