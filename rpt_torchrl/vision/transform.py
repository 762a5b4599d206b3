"""``LatentVisionTransform``: camera frames to one frozen-encoder latent token per camera.

A TorchRL :class:`~torchrl.envs.transforms.Compose` recipe in the manner of ``VIPTransform``
and ``VC1Transform``, with the cameras kept apart (RPT reads one token per camera):

    stack the cameras  [*, n_cams, H, W, 3] uint8      (TorchRL's Stack, into ``out_key``)
    ToTensorImage      [*, n_cams, 3, H, W] in [0, 1]
    resize             [*, n_cams, 3, S, S]            (a no-op when already S = encoder size)
    ObservationNorm    (x - mean) / std
    frozen ViT         [*, n_cams, D]                  (_FrozenEncoder, no_grad, eval mode)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, ContinuousBox, TensorSpec, Unbounded
from torchrl.envs.transforms import Compose, ObservationNorm, Stack, ToTensorImage, Transform
from torchrl.envs.transforms._base import _apply_to_composite
from torchrl.envs.transforms.utils import _set_missing_tolerance

from rpt_torchrl.keys import CAMERAS, LATENT_KEY, image_key
from rpt_torchrl.vision.checkpoint import IMAGENET_MEAN, IMAGENET_STD
from rpt_torchrl.vision.vit import ViTEncoder


class _EnvPathMixin:
    """``forward = _call`` and ``_reset`` under missing tolerance, as VIP's network transform."""

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            tensordict_reset = self._call(tensordict_reset)
        return tensordict_reset


class _ResizeImages(_EnvPathMixin, Transform):
    """Bilinear (antialiased) resize of ``[*, C, H, W]`` images to ``size``; a no-op at that size.

    TorchRL's ``Resize`` needs torchvision; this is the same map with ``torch.nn.functional``.
    """

    def __init__(self, size: int, *, in_keys: Sequence[NestedKey]) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.size = int(size)

    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        if images.shape[-2:] == (self.size, self.size):
            return images
        flat = images.reshape(-1, *images.shape[-3:])
        if flat.shape[0] == 0:
            return images.new_zeros(*images.shape[:-2], self.size, self.size)
        out = F.interpolate(flat, size=(self.size, self.size), mode="bilinear", antialias=True, align_corners=False)
        return out.reshape(*images.shape[:-2], self.size, self.size)

    @_apply_to_composite
    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        space = observation_spec.space
        if isinstance(space, ContinuousBox):
            space.low = self._apply_transform(space.low)
            space.high = self._apply_transform(space.high)
            observation_spec.shape = space.low.shape
        else:
            observation_spec.shape = torch.Size([*observation_spec.shape[:-2], self.size, self.size])
        return observation_spec


class _FrozenEncoder(_EnvPathMixin, Transform):
    """Runs a frozen encoder on normalized images ``[*, C, H, W] -> [*, D]`` under no_grad.

    With a ``rendered_key`` (bool ``[*B, 1]``), only the rows of the batch whose entry is true are
    encoded; the others' latents are zeros (their frames were never rendered).
    """

    def __init__(self, encoder: ViTEncoder, *, in_key: NestedKey, out_key: NestedKey, batch_size: int | None,
                 rendered_key: NestedKey | None = None) -> None:
        super().__init__(in_keys=[in_key] if rendered_key is None else [in_key, rendered_key], out_keys=[out_key])
        self.encoder = encoder.eval().requires_grad_(False)
        self.batch_size = batch_size
        self.rendered_key = rendered_key

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.rendered_key is None:
            return super()._call(next_tensordict)
        images = next_tensordict.get(self.in_keys[0], None)
        if images is None:
            if self.missing_tolerance:
                return next_tensordict
            raise KeyError(f"LatentVisionTransform: the stacked frames {self.in_keys[0]} are missing: call the whole "
                           "transform, whose first step stacks the cameras there.")
        rendered = next_tensordict.get(self.rendered_key)  # [*B, 1]
        batch = rendered.shape[:-1]
        rows = images.reshape(-1, *images.shape[len(batch):])  # [N, n_cams, 3, S, S]
        keep = rendered.reshape(-1).to(images.device)
        latents = images.new_zeros(rows.shape[0], *rows.shape[1:-3], self.encoder.latent_dim)
        if bool(keep.any()):
            latents[keep] = self._apply_transform(rows[keep])
        next_tensordict.set(self.out_keys[0], latents.reshape(*batch, *latents.shape[1:]))
        return next_tensordict

    def train(self, mode: bool = True) -> _FrozenEncoder:
        super().train(mode)
        self.encoder.eval()  # frozen: never dropout / batch-stat mode, whatever the parent does
        return self

    @torch.no_grad()
    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])  # [M, 3, S, S]
        dim = self.encoder.latent_dim
        if flat.shape[0] == 0:
            return images.new_zeros(*lead, dim)
        param = next(self.encoder.parameters())
        if param.device != flat.device:
            self.encoder.to(flat.device)
        if flat.dtype != param.dtype:
            flat = flat.to(param.dtype)
        step = self.batch_size or flat.shape[0]
        out = torch.cat([self.encoder(flat[i : i + step]) for i in range(0, flat.shape[0], step)], 0)
        return out.reshape(*lead, dim)

    forward = Transform._call

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        spec = observation_spec[self.in_keys[0]]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=torch.Size([*spec.shape[:-3], self.encoder.latent_dim]), dtype=torch.float32, device=spec.device
        )
        return observation_spec


class LatentVisionTransform(Compose):
    """Frozen-encoder latents of camera frames, one token per camera: ``[*, n_cams, D]``.

    uint8 frames ``[*, H, W, 3]`` of each camera in ``in_keys`` are stacked (in that order:
    the token order), scaled to ``[0, 1]`` (``ToTensorImage``), resized to the encoder's input
    size if they differ, normalized with ``mean``/``std`` (``ObservationNorm``) and encoded by
    the frozen encoder under ``no_grad``. Works on an env (``env.append_transform(t)``: the
    observation spec gains ``out_key`` as ``Unbounded`` float32 ``[n_cams, D]``), as a replay
    buffer's transform (any batch dims, e.g. ``[B, T]`` windows), or called on a tensordict.

    Args:
        encoder: a :class:`ViTEncoder` (its ``pool`` decides the token); set to eval mode,
            ``requires_grad_(False)``; it and the normalization move to the device of the
            frames they meet (or call ``.to(device)`` once, as for any transform).
        in_keys: camera image entries; defaults to all of :data:`rpt_torchrl.keys.CAMERAS`.
        out_key: where the latents go.

    Keyword Args:
        image_size: the side fed to the encoder; ``None`` is the encoder's ``image_size``
            (the only size its position embedding knows: another raises ``ValueError``).
        mean: per-channel mean the encoder was trained with (ImageNet's by default).
        std: per-channel std.
        del_keys: drop the images from data and spec (``False`` keeps them untouched).
        batch_size: images per encoder call (``None``: all at once).
        rendered_key: a bool ``[*B, 1]`` entry saying which rows' frames were rendered (an env
            with a :class:`~rpt_torchrl.envs.frames.FrameSchedule` writes
            :data:`~rpt_torchrl.keys.RENDERED_KEY`): only those are encoded, the others' latents
            are zeros. ``None`` (the default) encodes every row.

    .. note:: The latents are not flattened: RPT's tokenizer takes one token per camera.
        To feed a flat vector to an MLP, add ``FlattenObservation(-2, -1, [out_key])``.
        To train without running the ViT, write the latents once with
        :func:`~rpt_torchrl.vision.encode_dataset` instead of transforming sampled images.

    Examples:
        >>> from tensordict import TensorDict
        >>> from rpt_torchrl.vision import ViTEncoder
        >>> encoder = ViTEncoder(embed_dim=32, depth=1, num_heads=2, image_size=32, patch_size=8)
        >>> t = LatentVisionTransform(encoder, del_keys=True)
        >>> frames = {cam: torch.randint(0, 256, (4, 6, 64, 64, 3), dtype=torch.uint8) for cam in CAMERAS}
        >>> td = t(TensorDict({"observation": {"image": frames}}, [4, 6]))
        >>> td["observation", "latent"].shape  # [B, T, n_cams, D], 64 px resized to 32
        torch.Size([4, 6, 3, 32])
        >>> "image" in td["observation"].keys()
        False
    """

    def __init__(
        self,
        encoder: ViTEncoder,
        in_keys: Sequence[NestedKey] | None = None,
        out_key: NestedKey = LATENT_KEY,
        *,
        image_size: int | None = None,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        del_keys: bool = False,
        batch_size: int | None = None,
        rendered_key: NestedKey | None = None,
    ) -> None:
        in_keys = [image_key(c) for c in CAMERAS] if in_keys is None else list(in_keys)
        if not in_keys:
            raise ValueError("in_keys is empty: name at least one camera image entry.")
        if out_key in in_keys:
            raise ValueError(f"out_key={out_key!r} is also an input key; write the latents elsewhere.")
        size = encoder.image_size if image_size is None else int(image_size)
        if size != encoder.image_size:
            raise ValueError(
                f"image_size={image_size} differs from the encoder's image_size={encoder.image_size}, the only size "
                "its position embedding knows: leave image_size=None (frames are resized to the encoder's size)."
            )
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError(f"mean and std must be 3 per-channel values, std > 0; got mean={mean}, std={std}.")
        transforms = [
            Stack(in_keys, out_key, dim=-4, del_keys=del_keys),
            ToTensorImage(in_keys=[out_key]),
            _ResizeImages(size, in_keys=[out_key]),
            ObservationNorm(
                loc=torch.as_tensor(mean, dtype=torch.float32).view(3, 1, 1),
                scale=torch.as_tensor(std, dtype=torch.float32).view(3, 1, 1),
                in_keys=[out_key],
                standard_normal=True,
            ),
            _FrozenEncoder(encoder, in_key=out_key, out_key=out_key, batch_size=batch_size, rendered_key=rendered_key),
        ]
        super().__init__(*transforms)
        self.image_keys = in_keys
        self.out_key = out_key
        self.rendered_key = rendered_key
        self.image_size = size
        self.mean = tuple(float(m) for m in mean)
        self.std = tuple(float(s) for s in std)

    def _follow_device(self, tensordict: TensorDictBase) -> None:
        frames = tensordict.get(self.image_keys[0], None)
        norm = self.transforms[3]
        if isinstance(frames, torch.Tensor) and frames.device != norm.loc.device:
            self.to(frames.device)  # normalization buffers and encoder go where the data is

    def _has_frames(self, tensordict: TensorDictBase, *, all_missing_ok: bool = False) -> bool:
        """Whether every camera is there; else a one-line KeyError names the missing ones (all missing may be ok)."""
        missing = [k for k in self.image_keys if tensordict.get(k, None) is None]
        if not missing:
            return True
        if all_missing_ok and len(missing) == len(self.image_keys):
            return False
        raise KeyError(f"LatentVisionTransform: camera entries {missing} are missing (the tensordict holds "
                       f"{list(tensordict.keys(True, True))}); pass in_keys of the cameras it holds.")

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._has_frames(next_tensordict)
        self._follow_device(next_tensordict)
        return super()._call(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._has_frames(tensordict)
        self._follow_device(tensordict)
        return super().forward(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._has_frames(next_tensordict)
        return super()._step(tensordict, next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if not self._has_frames(tensordict_reset, all_missing_ok=True):
            return tensordict_reset  # a reset without frames: nothing to encode (Stack would fail on no input)
        return super()._reset(tensordict, tensordict_reset)

    def _check_cameras(self, observation_spec: TensorSpec) -> None:
        """Stack stacks whichever in_keys it finds; refuse missing or mismatched cameras instead."""
        if not isinstance(observation_spec, Composite):
            raise ValueError("LatentVisionTransform needs a Composite observation spec.")
        keys = list(observation_spec.keys(True, True))
        missing = [k for k in self.image_keys if k not in keys]
        if missing:
            raise ValueError(f"LatentVisionTransform: the env has no observation {missing}; its observations are "
                             f"{keys}. Pass in_keys of the cameras it renders.")
        first = observation_spec[self.image_keys[0]]
        for key in self.image_keys[1:]:
            if observation_spec[key].shape != first.shape or observation_spec[key].dtype != first.dtype:
                raise ValueError(
                    f"LatentVisionTransform: cameras differ in shape or dtype ({key}: {observation_spec[key].shape} "
                    f"vs {self.image_keys[0]}: {first.shape}); render them at one image size."
                )

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        self._check_cameras(observation_spec)
        return super().transform_observation_spec(observation_spec)

    def transform_output_spec(self, output_spec: TensorSpec) -> TensorSpec:
        self._check_cameras(output_spec["full_observation_spec"])
        return super().transform_output_spec(output_spec)

    @property
    def encoder(self) -> ViTEncoder:
        """The frozen encoder."""
        return self.transforms[-1].encoder

    @property
    def cameras(self) -> list[NestedKey]:
        """The image entries, in token order."""
        return list(self.image_keys)
