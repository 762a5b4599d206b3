"""Mask samplers for masked sensorimotor pre-training (``True`` = masked, shape ``[B, T, M]``).

Each strategy draws one mask ratio ``r`` per sample, uniformly from ``ratio_range``, and masks
exactly ``round(r * n)`` of the ``n`` units it works on (tokens, timesteps or modalities), as
MAE does, so realized ratios stay inside the range up to rounding. At least one unit is
always masked and at least one left visible: a fully visible or fully masked sample teaches
nothing.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

MaskSampler = Callable[..., torch.Tensor]


def _counts(batch: int, units: int, ratio_range: tuple[float, float], generator: torch.Generator | None,
            device: torch.device | str) -> torch.Tensor:
    low, high = ratio_range
    ratio = low + (high - low) * torch.rand(batch, generator=generator, device=device)
    return torch.floor(ratio * units + 0.5).long().clamp(1, max(units - 1, 1))


def _random_subset(batch: int, units: int, counts: torch.Tensor, generator: torch.Generator | None,
                   device: torch.device | str) -> torch.Tensor:
    # A random permutation per sample; its first `count` units are masked.
    ranks = torch.rand(batch, units, generator=generator, device=device).argsort(-1).argsort(-1)
    return ranks < counts[:, None]


def token_mask(batch: int, steps: int, modalities: int, ratio_range: tuple[float, float], *,
               generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> torch.Tensor:
    """Masks ``round(r·T·M)`` tokens chosen uniformly at random (RPT's default).

    Examples:
        >>> m = token_mask(2, 16, 5, (0.7, 0.9), generator=torch.Generator().manual_seed(0))
        >>> m.shape, bool(((m.float().mean((1, 2)) >= 0.69) & (m.float().mean((1, 2)) <= 0.91)).all())
        (torch.Size([2, 16, 5]), True)
    """
    counts = _counts(batch, steps * modalities, ratio_range, generator, device)
    return _random_subset(batch, steps * modalities, counts, generator, device).view(batch, steps, modalities)


def timestep_mask(batch: int, steps: int, modalities: int, ratio_range: tuple[float, float], *,
                  generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> torch.Tensor:
    """Masks all tokens of ``round(r·T)`` randomly chosen timesteps."""
    counts = _counts(batch, steps, ratio_range, generator, device)
    per_step = _random_subset(batch, steps, counts, generator, device)
    return per_step[:, :, None].expand(batch, steps, modalities).clone()


def modality_mask(batch: int, steps: int, modalities: int, ratio_range: tuple[float, float], *,
                  generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> torch.Tensor:
    """Masks all timesteps of ``round(r·M)`` randomly chosen modalities (at most ``M - 1``)."""
    counts = _counts(batch, modalities, ratio_range, generator, device)
    per_modality = _random_subset(batch, modalities, counts, generator, device)
    return per_modality[:, None, :].expand(batch, steps, modalities).clone()


def causal_mask(batch: int, steps: int, modalities: int, ratio_range: tuple[float, float], *,
                generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> torch.Tensor:
    """Masks the last ``round(r·T·M)`` tokens of the interleaved sequence: the future.

    This is token masking "sorted" so that masked tokens come after every visible one;
    attention stays bidirectional.
    """
    units = steps * modalities
    counts = _counts(batch, units, ratio_range, generator, device)
    position = torch.arange(units, device=device)
    return (position[None, :] >= units - counts[:, None]).view(batch, steps, modalities)


MASK_SAMPLERS: dict[str, MaskSampler] = {
    "token": token_mask,
    "timestep": timestep_mask,
    "modality": modality_mask,
    "causal": causal_mask,
}
"""The four strategies of :attr:`RPTConfig.masking`, by name."""
