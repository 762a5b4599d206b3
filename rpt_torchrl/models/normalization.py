"""Input standardization whose statistics travel inside the model's state dict."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

MIN_STD = 1e-4
"""Floor on a standard deviation, so a constant dimension (a gripper never opened) cannot blow up."""


class Standardizer(nn.Module):
    """``(x - mean) / std`` per last dimension; the identity until :meth:`set_statistics`.

    The statistics are buffers, so they are saved with the model and restored from a
    checkpoint: evaluation never recomputes them (the classic fine-tune/eval mismatch).

    Args:
        dim: size of the last dimension.

    Examples:
        >>> s = Standardizer(2)
        >>> s.set_statistics(mean=[1.0, 2.0], std=[2.0, 4.0])
        >>> s(torch.tensor([3.0, 6.0]))
        tensor([1., 1.])
        >>> s.denormalize(torch.tensor([1.0, 1.0]))
        tensor([3., 6.])
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.register_buffer("is_set", torch.tensor(False))

    def set_statistics(self, *, mean: Sequence[float] | torch.Tensor, std: Sequence[float] | torch.Tensor) -> None:
        mean = torch.as_tensor(mean, dtype=torch.float32).flatten()
        std = torch.as_tensor(std, dtype=torch.float32).flatten()
        if mean.shape != self.mean.shape or std.shape != self.std.shape:
            raise ValueError(
                f"statistics of size mean={tuple(mean.shape)}, std={tuple(std.shape)} do not fit a "
                f"{self.mean.numel()}-dim input: compute them on data of the model's input size."
            )
        if not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise ValueError("statistics contain NaN or inf: recompute them from a dataset without NaN entries.")
        self.mean.copy_(mean)
        self.std.copy_(std.clamp_min(MIN_STD))
        self.is_set.fill_(True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


def flat_statistics(tensor: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean and std over all but the last dimension (e.g. latents ``[N, cams, D]`` → ``[D]``)."""
    x = tensor.reshape(-1, tensor.shape[-1]).double()
    return {"mean": x.mean(0).float(), "std": x.std(0, unbiased=False).float()}


def statistics_from_meta(stats: Mapping[str, Mapping[str, Sequence[float]]], name: str) -> dict[str, torch.Tensor]:
    """Reads ``meta.json``-style statistics (``{"state": {"mean": [...], "std": [...]}}``)."""
    if name not in stats or "mean" not in stats[name] or "std" not in stats[name]:
        raise ValueError(f"the dataset statistics have no mean/std for {name!r}; collect or encode the dataset again.")
    return {"mean": torch.tensor(stats[name]["mean"]), "std": torch.tensor(stats[name]["std"])}
