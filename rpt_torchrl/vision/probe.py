"""Are latents informative? A closed-form ridge probe from frozen latents to privileged state.

The probe is linear and fit in closed form, so what it measures is the encoder, not the
probe's training: features are the latents of all cameras concatenated, targets e.g.
``("privileged", "object_pos")`` flattened, and train / test are split **by episode** (frames
of one episode are near-duplicates; splitting rows would leak). The ridge strength is chosen
on a validation split of the training episodes, then the probe is refit on all of them.
"""

from __future__ import annotations

import logging
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import torch

from rpt_torchrl.keys import EPISODE_KEY, PRIVILEGED, image_key

logger = logging.getLogger(__name__)

DEFAULT_ALPHAS = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5)


def ridge_fit(x: torch.Tensor, y: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form ridge regression ``y ~ x @ W + b`` (bias not penalised), in float64.

    Returns ``(W [F, T], b [T])``.
    """
    x, y = x.double(), y.double()
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    gram = xc.T @ xc + alpha * torch.eye(x.shape[1], dtype=x.dtype)
    w = torch.linalg.solve(gram, xc.T @ yc)
    return w, my - mx @ w


def r2_score(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Coefficient of determination averaged uniformly over target dimensions.

    Dimensions constant in ``target`` are left out (their R² is undefined).

    Examples:
        >>> y = torch.randn(100, 2)
        >>> r2_score(y, y), abs(round(r2_score(torch.zeros(100, 2) + y.mean(0), y), 6))
        (1.0, 0.0)
    """
    pred, target = pred.double(), target.double()
    ss_res = ((target - pred) ** 2).sum(0)
    ss_tot = ((target - target.mean(0)) ** 2).sum(0)
    ok = ss_tot > 1e-12
    if not ok.any():
        raise ValueError("every target dimension is constant on the test split: R² is undefined.")
    return float((1 - ss_res[ok] / ss_tot[ok]).mean())


def _split_groups(groups: torch.Tensor, fraction: float, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    ids = groups.unique()
    if len(ids) < 2:
        raise ValueError(f"need at least 2 episodes to split by episode; got {len(ids)}.")
    perm = ids[torch.randperm(len(ids), generator=generator)]
    n_test = min(len(ids) - 1, max(1, int(round(len(ids) * fraction))))
    test_ids = perm[:n_test]
    test = torch.isin(groups, test_ids)
    return ~test, test


def linear_probe(
    features: torch.Tensor,
    targets: torch.Tensor,
    groups: torch.Tensor,
    *,
    test_fraction: float = 0.25,
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    seed: int = 0,
) -> dict[str, Any]:
    """Ridge probe ``features -> targets`` with a train/test split by ``groups`` (episodes).

    Features are standardized with the training statistics; the ridge strength is the one
    of ``alphas`` with the best R² on a held-out quarter of the training groups.

    Args:
        features: ``[N, F]``.
        targets: ``[N, T]`` (or ``[N, ...]``, flattened).
        groups: ``[N]`` episode ids; no group is in both train and test.

    Keyword Args:
        test_fraction: fraction of groups held out for the test R².
        alphas: ridge strengths to choose from.
        seed: seeds the splits.

    Returns:
        ``{"r2": test R², "train_r2", "alpha", "num_train", "num_test", "num_features"}``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(400, 5, generator=g)
        >>> y = x[:, :2] * 3 + 0.01 * torch.randn(400, 2, generator=g)
        >>> episodes = torch.arange(400) // 20
        >>> round(linear_probe(x, y, episodes)["r2"], 3)
        1.0
        >>> linear_probe(torch.randn(400, 5, generator=g), y, episodes)["r2"] < 0.1
        True
    """
    x = features.reshape(features.shape[0], -1).double()
    y = targets.reshape(targets.shape[0], -1).double()
    if not (x.shape[0] == y.shape[0] == groups.shape[0]):
        raise ValueError(f"features, targets and groups have {x.shape[0]}, {y.shape[0]}, {groups.shape[0]} rows.")
    generator = torch.Generator().manual_seed(seed)
    train, test = _split_groups(groups, test_fraction, generator)
    fit, val = _split_groups(groups[train], 0.25, generator)
    mean, std = x[train].mean(0), x[train].std(0).clamp_min(1e-8)
    xs = (x - mean) / std
    x_train, y_train = xs[train], y[train]
    scores = {}
    for alpha in alphas:
        w, b = ridge_fit(x_train[fit], y_train[fit], alpha)
        scores[alpha] = r2_score(x_train[val] @ w + b, y_train[val])
    alpha = max(scores, key=scores.get)
    w, b = ridge_fit(x_train, y_train, alpha)
    return {
        "r2": r2_score(xs[test] @ w + b, y[test]),
        "train_r2": r2_score(x_train @ w + b, y_train),
        "alpha": alpha,
        "num_train": int(train.sum()),
        "num_test": int(test.sum()),
        "num_features": x.shape[1],
    }


@torch.no_grad()
def encode_images(
    encoder: torch.nn.Module,
    images: torch.Tensor,
    *,
    mean: Sequence[float],
    std: Sequence[float],
    batch_size: int = 256,
) -> torch.Tensor:
    """Latents ``[N, D]`` of uint8 frames ``[N, H, W, 3]``, resized to the encoder's size, in batches."""
    from rpt_torchrl.vision.mae import _resize, normalize_frames

    encoder.eval()
    out = []
    for start in range(0, images.shape[0], batch_size):
        x = normalize_frames(images[start : start + batch_size], mean=mean, std=std)
        out.append(encoder(_resize(x, encoder.image_size)))
    return torch.cat(out, 0)


def privileged_target(data, spec: str) -> torch.Tensor:
    """The probe target ``spec`` from a dataset's rows: ``NAME`` or ``NAME:sorted|mean|target``.

    ``NAME`` is a ``("privileged", NAME)`` entry, flattened. For per-object entries
    ``[N, K, 3]`` (``object_pos``): ``:sorted`` orders each frame's objects by x, ``:mean``
    takes their centroid and ``:target`` the task's target object (the red cube of pick and
    stack: the one the policy must find). Object *slots* are not visible in the pixels (the
    distractors' colours are random), so the slot-ordered target is not identifiable from
    images; the other three are.

    Examples:
        >>> from tensordict import TensorDict
        >>> pos = torch.tensor([[[0.5, 0.0, 0.0], [0.25, 1.0, 0.0]]])
        >>> data = TensorDict({"privileged": {"object_pos": pos}}, [1])
        >>> privileged_target(data, "object_pos:sorted").tolist()
        [[0.25, 1.0, 0.0, 0.5, 0.0, 0.0]]
        >>> privileged_target(data, "object_pos:mean").tolist()
        [[0.375, 0.5, 0.0]]
        >>> data["privileged", "target"] = torch.tensor([[1]])
        >>> privileged_target(data, "object_pos:target").tolist()
        [[0.25, 1.0, 0.0]]
    """
    name, _, mode = spec.partition(":")
    y = data.get((PRIVILEGED, name)).float()
    if mode:
        if y.ndim != 3:
            raise ValueError(f"target {spec!r}: ':{mode}' needs per-object [N, K, D] data; {name} is {list(y.shape)}.")
        if mode == "sorted":
            y = torch.gather(y, 1, y[..., 0].argsort(dim=1).unsqueeze(-1).expand_as(y))
        elif mode == "mean":
            y = y.mean(1)
        elif mode == "target":
            index = data.get((PRIVILEGED, "target")).reshape(-1).long()
            y = y[torch.arange(y.shape[0]), index]
        else:
            raise ValueError(f"target {spec!r}: mode {mode!r} is unknown; allowed: 'sorted', 'mean', 'target'.")
    return y.reshape(y.shape[0], -1)


def probe_dataset(
    path: str | os.PathLike,
    encoders: dict[str, torch.nn.Module],
    *,
    targets: Sequence[str] = ("object_pos",),
    max_steps: int | None = 3000,
    mean: Sequence[float] | None = None,
    std: Sequence[float] | None = None,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Probes privileged targets from each encoder's latents of all cameras of a dataset.

    Each encoder encodes the (subsampled) frames once; every target is probed from the same
    features, with the same episode split for every encoder.

    Args:
        path: a dataset directory with camera images and privileged state.
        encoders: name -> encoder (e.g. ``{"trained": mae, "random": same arch, fresh}``).

    Keyword Args:
        targets: :func:`privileged_target` specs, e.g. ``"object_pos:mean"``, ``"tcp_pos"``.
        max_steps: subsample evenly to at most this many steps (``None``: all).
        mean: input normalization (``None``: ImageNet).
        std: input normalization (``None``: ImageNet).
        seed: seeds the episode split.

    Returns:
        ``{target: {encoder name: linear_probe result + "num_steps"}}``.
    """
    from tensordict import TensorDict

    from rpt_torchrl.data import read_meta
    from rpt_torchrl.vision.checkpoint import IMAGENET_MEAN, IMAGENET_STD

    meta = read_meta(path)
    data = TensorDict.load_memmap(pathlib.Path(path) / meta["data_dir"])
    n = data.shape[0]
    rows = torch.arange(n)
    if max_steps is not None and n > max_steps:
        rows = torch.linspace(0, n - 1, max_steps).round().long().unique()
    subset = data[rows]
    groups = subset.get(EPISODE_KEY)
    features = {}
    for name, encoder in encoders.items():
        features[name] = torch.cat([
            encode_images(encoder, subset.get(image_key(cam)), mean=mean or IMAGENET_MEAN, std=std or IMAGENET_STD)
            for cam in meta["cameras"]
        ], -1)  # [n, n_cams * D]
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for spec in targets:
        y = privileged_target(subset, spec)
        results[spec] = {}
        for name, x in features.items():
            results[spec][name] = linear_probe(x, y, groups, seed=seed) | {"num_steps": len(rows)}
            logger.info("probe %s -> %s on %s: R² %.3f", name, spec, path, results[spec][name]["r2"])
    return results
