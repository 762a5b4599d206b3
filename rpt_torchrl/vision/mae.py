"""In-domain MAE pre-training of a :class:`ViTEncoder` on the camera frames of our datasets.

He et al.'s masked autoencoder, at the scale of this project: 75% of the patches of each
frame are hidden, the encoder sees the rest, a light decoder (``decoder_embed``,
``decoder_blocks``, ``decoder_norm``, ``decoder_pred``, ``mask_token``: MAE's names, which
:func:`~rpt_torchrl.vision.checkpoint.clean_state_dict` drops on loading) predicts the
per-patch normalized pixels of the hidden patches, and the loss is their mean squared error.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from rpt_torchrl.atomic import save_figure_atomic
from rpt_torchrl.keys import image_key
from rpt_torchrl.vision.checkpoint import IMAGENET_MEAN, IMAGENET_STD, save_encoder
from rpt_torchrl.models.transformer import Block
from rpt_torchrl.vision.vit import POOLS, ViTEncoder, init_weights, sincos_pos_embed

logger = logging.getLogger(__name__)


class MAE(nn.Module):
    """Masked autoencoder around a :class:`ViTEncoder` (which stays usable on its own).

    Args:
        encoder: the ViT to pre-train.

    Keyword Args:
        decoder_dim: decoder token width.
        decoder_depth: decoder blocks.
        decoder_heads: decoder attention heads.
        mask_ratio: fraction of patches hidden from the encoder.
        norm_pix_loss: targets are pixels normalized per patch (MAE's best setting).

    Examples:
        >>> enc = ViTEncoder(embed_dim=64, depth=1, num_heads=4, image_size=32, patch_size=8)
        >>> mae = MAE(enc, decoder_dim=32, decoder_depth=1, decoder_heads=4)
        >>> loss, pred, mask = mae(torch.randn(2, 3, 32, 32))
        >>> pred.shape, mask.shape, int(mask[0].sum())  # 16 patches, 12 hidden
        (torch.Size([2, 16, 192]), torch.Size([2, 16]), 12)
    """

    def __init__(
        self,
        encoder: ViTEncoder,
        *,
        decoder_dim: int = 128,
        decoder_depth: int = 2,
        decoder_heads: int = 4,
        mask_ratio: float = 0.75,
        norm_pix_loss: bool = True,
    ) -> None:
        super().__init__()
        if not 0.0 < mask_ratio < 1.0:
            raise ValueError(f"mask_ratio must be in (0, 1); got {mask_ratio}.")
        self.encoder = encoder
        self.mask_ratio = mask_ratio
        self.norm_pix_loss = norm_pix_loss
        arch = encoder.arch
        self.decoder_embed = nn.Linear(arch.embed_dim, decoder_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, decoder_dim))
        self.decoder_pos_embed = nn.Parameter(
            sincos_pos_embed(decoder_dim, arch.grid_size).unsqueeze(0), requires_grad=False
        )  # [1, 1 + N, Dd], fixed
        self.decoder_blocks = nn.ModuleList(
            [Block(decoder_dim, decoder_heads, arch.mlp_ratio, eps=1e-6) for _ in range(decoder_depth)]
        )
        self.decoder_norm = nn.LayerNorm(decoder_dim, eps=1e-6)
        self.decoder_pred = nn.Linear(decoder_dim, arch.patch_size**2 * 3)
        for module in (self.decoder_embed, self.decoder_blocks, self.decoder_norm, self.decoder_pred):
            module.apply(init_weights)
        nn.init.normal_(self.mask_token, std=0.02)

    def patchify(self, images: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W] -> [B, N, p*p*3]``, patches in row-major order, pixels (p, q, c)."""
        p = self.encoder.arch.patch_size
        B, C, H, W = images.shape
        x = images.reshape(B, C, H // p, p, W // p, p)
        x = torch.einsum("nchpwq->nhwpqc", x)
        return x.reshape(B, (H // p) * (W // p), p * p * C)

    def random_masking(self, batch: int, *, device=None, generator: torch.Generator | None = None):
        """Per-image random split of the patches: ``keep [B, K]``, ``mask [B, N]`` (1: hidden), ``restore [B, N]``."""
        n = self.encoder.arch.num_patches
        keep_count = max(1, int(round(n * (1 - self.mask_ratio))))
        # drawn where the generator lives (a CPU generator can seed masks of images on a GPU)
        where = generator.device if generator is not None else device
        noise = torch.rand(batch, n, device=where, generator=generator).to(device)
        shuffle = noise.argsort(dim=1)
        restore = shuffle.argsort(dim=1)
        keep = shuffle[:, :keep_count]
        mask = torch.ones(batch, n, device=device)
        mask[:, :keep_count] = 0
        mask = torch.gather(mask, 1, restore)
        return keep, mask, restore

    def forward(self, images: torch.Tensor, *, generator: torch.Generator | None = None):
        """Returns ``(loss, pred [B, N, p*p*3], mask [B, N])`` for normalized images ``[B, 3, H, W]``."""
        B = images.shape[0]
        keep, mask, restore = self.random_masking(B, device=images.device, generator=generator)
        latent = self.encoder.forward_visible(images, keep)  # [B, 1 + K, D]
        x = self.decoder_embed(latent)  # [B, 1 + K, Dd]
        n = mask.shape[1]
        fill = self.mask_token.expand(B, n + 1 - x.shape[1], -1)
        patches = torch.cat([x[:, 1:], fill], dim=1)  # [B, N, Dd], shuffled order
        patches = torch.gather(patches, 1, restore.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
        x = torch.cat([x[:, :1], patches], dim=1) + self.decoder_pos_embed  # [B, 1 + N, Dd]
        for block in self.decoder_blocks:
            x = block(x)
        pred = self.decoder_pred(self.decoder_norm(x))[:, 1:]  # [B, N, p*p*3]
        target = self.patchify(images)
        if self.norm_pix_loss:
            mean = target.mean(-1, keepdim=True)
            var = target.var(-1, keepdim=True)
            target = (target - mean) / (var + 1e-6) ** 0.5
        loss = ((pred - target) ** 2).mean(-1)  # [B, N]
        loss = (loss * mask).sum() / mask.sum()
        return loss, pred, mask


def normalize_frames(
    frames: torch.Tensor, *, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD
) -> torch.Tensor:
    """uint8 ``[*, H, W, 3]`` frames to normalized float ``[*, 3, H, W]`` (``/255``, then mean/std).

    The same maps as :class:`~rpt_torchrl.vision.LatentVisionTransform` (``ToTensorImage``
    then ``ObservationNorm``), without resizing.

    Examples:
        >>> normalize_frames(torch.full((2, 4, 4, 3), 255, dtype=torch.uint8))[0, :, 0, 0]
        tensor([2.2489, 2.4286, 2.6400])
    """
    x = frames.permute(*range(frames.ndim - 3), -1, -3, -2).float().div(255)
    m = torch.as_tensor(mean, dtype=x.dtype, device=x.device).view(3, 1, 1)
    s = torch.as_tensor(std, dtype=x.dtype, device=x.device).view(3, 1, 1)
    return (x - m) / s


@dataclasses.dataclass
class MAEConfig:
    """What ``rpt-torchrl pretrain-vision`` trains. Defaults fit a 2-core CPU.

    The default is ``vit_tiny``'s width (192, 3 heads) at half its depth (6 blocks), 64 px
    frames in 8-px patches: about 1 s a step of 64 frames on one busy CPU core, so the
    2000 default steps take about half an hour; ``steps=200`` gives a usable encoder in minutes.

    Attributes:
        arch: a named architecture (``vit_tiny``, ``vit_small``, ...).
        image_size: frames are resized to this side (the datasets' own size if equal).
        patch_size: patch side in pixels (8 at 64 px: 64 patches a frame).
        depth: Transformer blocks; 6 by default (half of ``vit_tiny``'s 12, to fit a CPU),
            whatever ``arch`` is; ``None`` takes the named architecture's depth.
        steps: optimizer steps.
        batch_size: frames per step, drawn uniformly from all steps and cameras.
        lr: peak learning rate of AdamW (after linear warmup, then cosine to 0).
        weight_decay: AdamW weight decay.
        warmup_steps: linear warmup steps (``None``: 5% of ``steps``).
        mask_ratio: hidden fraction of patches.
        norm_pix_loss: targets are per-patch normalized pixels (MAE's best setting on ImageNet);
            ``False`` keeps absolute colour in the target, which on this scene's 64 px frames
            made the latents hold the red cube's position better (``results/README.md``).
        decoder_dim: decoder width.
        decoder_depth: decoder blocks.
        decoder_heads: decoder heads.
        pool: the latent stored with the encoder: ``mean`` of the patch tokens (RPT), ``cls``,
            or ``keypoints`` (each channel's spatial soft-argmax, ``2 x`` the width; keeps where
            things are, which the mean loses on this scene's small frames).
        seed: seeds initialisation, frame sampling and masks.
        threads: torch CPU threads (``None``: torch's default; 1 is often faster on a
            shared 2-core machine, where two OpenMP threads wait on each other).
        save_every: also write the encoder every this many steps (``None``: at the end only).
    """

    arch: str = "vit_tiny"
    image_size: int = 64
    patch_size: int = 8
    depth: int | None = 6
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_steps: int | None = None
    mask_ratio: float = 0.75
    norm_pix_loss: bool = True
    decoder_dim: int = 128
    decoder_depth: int = 2
    decoder_heads: int = 4
    pool: str = "mean"
    seed: int = 0
    threads: int | None = None
    save_every: int | None = None

    def __post_init__(self) -> None:
        for name in ("image_size", "patch_size", "steps", "batch_size", "decoder_dim", "decoder_depth"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int; got {value!r}.")
        if self.depth is not None and (not isinstance(self.depth, int) or self.depth < 1):
            raise ValueError(f"depth must be a positive int or None (the arch's depth); got {self.depth!r}.")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0; got {self.lr}.")
        if not 0.0 < self.mask_ratio < 1.0:
            raise ValueError(f"mask_ratio must be in (0, 1); got {self.mask_ratio}.")
        if self.pool not in POOLS:
            raise ValueError(f"pool={self.pool!r} is unknown; allowed: {list(POOLS)}.")
        if self.warmup_steps is not None and not 0 <= self.warmup_steps <= self.steps:
            raise ValueError(f"warmup_steps={self.warmup_steps} must be in [0, steps={self.steps}] (or None: 5% of steps).")
        if self.save_every is not None and self.save_every < 1:
            raise ValueError(f"save_every must be >= 1 or None (the end only); got {self.save_every}.")

    @property
    def warmup(self) -> int:
        """The warm-up length in steps (``warmup_steps``, or 5% of ``steps``)."""
        return self.warmup_steps if self.warmup_steps is not None else max(1, self.steps // 20)

    def train_config(self, *, logger: str = "none", bf16: bool = False):
        """The shared loop's :class:`~rpt_torchrl.train.TrainConfig` for this run: one epoch of
        ``steps``, AdamW with MAE's ``betas=(0.9, 0.95)``, warm-up then cosine, gradients clipped at 1.

        Keyword Args:
            logger: the run directory's logger. Defaults to ``"none"``.
            bf16: bfloat16 autocast. Defaults to ``False``.

        Examples:
            >>> MAEConfig(steps=100, warmup_steps=10).train_config().warmup_epochs
            0.1
        """
        from rpt_torchrl.train.loop import TrainConfig

        return TrainConfig(epochs=1, batch_size=self.batch_size, lr=self.lr, weight_decay=self.weight_decay,
                           warmup_epochs=self.warmup / self.steps, grad_clip=1.0, val_fraction=0.0, seed=self.seed,
                           logger=logger, betas=(0.9, 0.95), bf16=bf16)

    def build_encoder(self) -> ViTEncoder:
        """A freshly initialised encoder of this config's shape (seeded by ``seed``)."""
        torch.manual_seed(self.seed)
        base = ViTEncoder.from_name(self.arch, image_size=self.image_size, patch_size=self.patch_size, pool=self.pool)
        if self.depth is None or self.depth == base.arch.depth:
            return base
        return ViTEncoder.from_arch(dataclasses.replace(base.arch, depth=self.depth), pool=self.pool)

    def build_model(self) -> MAE:
        """A freshly initialised MAE of this config: :meth:`build_encoder` and its decoder."""
        return MAE(self.build_encoder(), decoder_dim=self.decoder_dim, decoder_depth=self.decoder_depth,
                   decoder_heads=self.decoder_heads, mask_ratio=self.mask_ratio, norm_pix_loss=self.norm_pix_loss)


class FrameSampler:
    """Uniform random camera frames from one or more datasets (all steps, all cameras).

    Frames stay memory-mapped on disk; each draw reads ``batch_size`` (row, camera) pairs.

    Args:
        paths: dataset directories (``rpt-torchrl collect`` output) with camera images.

    Keyword Args:
        cameras: cameras to draw from (``None``: all the datasets have).
        generator: seeds the draws.
    """

    def __init__(
        self,
        paths: Sequence[str | os.PathLike],
        *,
        cameras: Sequence[str] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        from tensordict import TensorDict

        from rpt_torchrl.data import DatasetError, read_meta

        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.images: list[torch.Tensor] = []
        self.sources: list[dict[str, Any]] = []
        for path in paths:
            meta = read_meta(path)
            cams = list(cameras) if cameras is not None else list(meta.get("cameras") or [])
            if not cams:
                raise DatasetError(
                    f"{path} has no camera images (collected with from_pixels=False); collect it with --cameras."
                )
            data = TensorDict.load_memmap(pathlib.Path(path) / meta["data_dir"])
            for cam in cams:
                if image_key(cam) not in data.keys(True, True):
                    raise DatasetError(f"{path} has no images of camera {cam!r}; it has {meta.get('cameras')}.")
                self.images.append(data.get(image_key(cam)))
            self.sources.append({"path": str(path), "task": meta["task"], "num_steps": meta["num_steps"],
                                 "cameras": cams, "image_size": meta.get("image_size")})
        sizes = {tuple(img.shape[1:]) for img in self.images}
        if len(sizes) != 1:
            raise DatasetError(f"datasets {list(map(str, paths))} have frames of different shapes {sorted(sizes)}.")
        self.frame_shape = sizes.pop()
        self.lengths = torch.tensor([img.shape[0] for img in self.images])
        self.generator = generator

    def __len__(self) -> int:
        return int(self.lengths.sum())

    def sample(self, batch_size: int) -> torch.Tensor:
        """``batch_size`` uint8 frames ``[B, H, W, 3]``, drawn uniformly over all frames."""
        flat = torch.randint(len(self), (batch_size,), generator=self.generator)
        offsets = torch.cumsum(self.lengths, 0)
        source = torch.searchsorted(offsets, flat, right=True)
        out = torch.empty(batch_size, *self.frame_shape, dtype=torch.uint8)
        for s in source.unique().tolist():
            sel = (source == s).nonzero().squeeze(-1)
            rows = flat[sel] - (offsets[s] - self.lengths[s])
            rows, order = rows.sort()  # sorted reads from the memmap
            out[sel[order]] = self.images[s][rows]
        return out


def _resize(images: torch.Tensor, size: int) -> torch.Tensor:
    if images.shape[-1] == size and images.shape[-2] == size:
        return images
    return torch.nn.functional.interpolate(images, size=(size, size), mode="bilinear", antialias=True,
                                           align_corners=False)


def save_loss_curve(losses: Sequence[float], path: str | os.PathLike, *, title: str = "MAE loss") -> pathlib.Path:
    """A PNG of a loss curve (raw and smoothed), written atomically with matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = pathlib.Path(path)
    steps = list(range(1, len(losses) + 1))
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(steps, losses, alpha=0.35, label="per step")
    window = max(1, len(losses) // 50)
    if window > 1:
        t = torch.tensor(losses, dtype=torch.float64)
        smooth = torch.nn.functional.avg_pool1d(t.view(1, 1, -1), window, stride=1).view(-1).tolist()
        ax.plot(steps[window - 1 :], smooth, label=f"mean of {window}")
    ax.set_xlabel("step")
    ax.set_ylabel("masked-patch MSE (normalized pixels)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    try:
        save_figure_atomic(fig, path)
    finally:
        plt.close(fig)
    return path


def _source(frames: FrameSampler, config: MAEConfig, losses: list[float], device: torch.device) -> dict[str, Any]:
    # No wall time here: the file is then a function of the data, the config and the arithmetic alone, so
    # its digest (what evaluations and tables record) names the weights; a rebuild that trains the same
    # weights writes the same bytes. The time is in the run's summary and the pipeline's timings.
    return {
        "method": "mae",
        "datasets": frames.sources,
        "config": dataclasses.asdict(config),
        "steps_done": len(losses),
        "losses": list(losses),
        "device": str(device),
    }


class MAELoss(nn.Module):
    """MAE as a loss of the shared training loop: ``{"loss_mae": masked-patch MSE}`` of a batch's images.

    Args:
        mae: the masked autoencoder.

    Keyword Args:
        generator: draws the masks. Defaults to ``None`` (torch's global generator).
        in_key: the batch entry holding normalized images ``[B, 3, H, W]``. Defaults to ``"pixels"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> enc = ViTEncoder(embed_dim=64, depth=1, num_heads=4, image_size=32, patch_size=8)
        >>> loss = MAELoss(MAE(enc, decoder_dim=32, decoder_depth=1, decoder_heads=4))
        >>> list(loss(TensorDict({"pixels": torch.randn(2, 3, 32, 32)}, [2])).keys())
        ['loss_mae']
    """

    def __init__(self, mae: MAE, *, generator: torch.Generator | None = None, in_key: str = "pixels") -> None:
        super().__init__()
        self.mae, self.generator, self.in_key = mae, generator, in_key

    def forward(self, batch: TensorDictBase) -> TensorDict:
        loss, _, _ = self.mae(batch.get(self.in_key), generator=self.generator)
        return TensorDict({"loss_mae": loss}, [])


def pretrain_mae(
    paths: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config: MAEConfig | None = None,
    *,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
    run_dir: str | os.PathLike | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    device: str | torch.device = "auto",
    bf16: bool | None = None,
) -> dict[str, Any]:
    """Pre-trains an encoder with MAE on the frames of ``paths``; writes it to ``out``.

    Writes ``out`` (our encoder file, atomically, loadable with
    :func:`~rpt_torchrl.vision.load_encoder`) and ``out`` with suffix ``.loss.png``
    (the loss curve). The encoder file's ``source`` records the datasets, the config, the
    loss curve and the run time. Training runs through the project's one loop
    (:func:`~rpt_torchrl.train.fit`'s :class:`~rpt_torchrl.train.Trainer`).

    Args:
        paths: dataset directories with camera images.
        out: encoder file to write.
        config: the hyper-parameters (``None``: :class:`MAEConfig` defaults).

    Keyword Args:
        progress: show a tqdm bar. Defaults to ``True``.
        callback: called as ``callback(step, loss)`` after each step. Defaults to ``None``.
        run_dir: a run directory for checkpoints (every ``save_every`` steps and at the end),
            so that ``resume`` continues exactly. Defaults to ``None``: no checkpoint.
        resume: continue the run in ``run_dir``. Defaults to ``False``.
        stop_after: stop after this many steps of this call (then ``resume``). Defaults to ``None``.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K`` (:func:`~rpt_torchrl.device.resolve_device`):
            where the MAE trains (frames are drawn on the CPU, moved there as uint8). Like ``threads``,
            not part of the run's settings; recorded in the encoder file's ``source``. Defaults to ``"auto"``.
        bf16: bfloat16 autocast (:func:`~rpt_torchrl.device.use_bf16`). Defaults to ``None``: on a
            CUDA device, not on the CPU.

    Returns:
        A summary: ``out``, ``loss_png``, ``losses``, ``seconds``, ``frames``, ``finished``, ``device``.
    """
    from rpt_torchrl.device import resolve_device, to_device, use_bf16
    from rpt_torchrl.train.distributed import DistInfo
    from rpt_torchrl.train.loop import Trainer, Update

    device = resolve_device(device)
    config = config or MAEConfig()
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if resume and run_dir is None:
        raise ValueError("resume=True needs the run directory the checkpoints are in: pass run_dir=.")
    if config.threads:
        torch.set_num_threads(config.threads)
    out = pathlib.Path(out)
    generator = torch.Generator().manual_seed(config.seed)
    frames = FrameSampler(paths, generator=generator)
    model = config.build_model().to(device)
    encoder = model.encoder
    logger.info("MAE: %s on %d frames from %s, %d steps of %d", encoder.extra_repr(), len(frames),
                [str(p) for p in paths], config.steps, config.batch_size)

    def sample() -> TensorDict:
        # uint8 frames cross to the device (a quarter of the float bytes), then are normalized there
        images = _resize(normalize_frames(to_device(frames.sample(config.batch_size), device)), config.image_size)
        return TensorDict({"pixels": images}, [config.batch_size])

    def losses() -> list[float]:
        return [loss for _, loss in trainer.history["train"]]

    def on_step(done: int, _: Any) -> None:
        if callback is not None:
            callback(done - 1, trainer.history["train"][-1][1])
        if config.save_every and done % config.save_every == 0 and done < config.steps:
            save_encoder(out, encoder, source=_source(frames, config, losses(), device))
            logger.info("MAE: step %d, loss %.4f; wrote %s", done, trainer.history["train"][-1][1], out)

    def load_state(state: dict[str, Any]) -> None:
        model.load_state_dict(state["model"])
        generator.set_state(state["generator"])  # frames and masks continue where they stopped

    # threads and save_every (like device and bf16, arguments) change how the run goes, not what it computes.
    settings = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("threads", "save_every")}
    trainer = Trainer(
        kind="mae", loss_module=MAELoss(model, generator=generator), sample=sample, steps_per_epoch=config.steps,
        config=config.train_config(logger="none" if run_dir is None else "csv", bf16=use_bf16(device, bf16)),
        updates=[Update(model.named_parameters())], out=run_dir,
        identity={"mae_config": settings, "data": [str(pathlib.Path(p).resolve()) for p in paths]},
        model_state=lambda: {"model": model.state_dict(), "generator": generator.get_state()},
        load_model_state=load_state, extra={"encoder_file": str(out)}, on_step=on_step,
        checkpoint_every=config.save_every, progress=progress, dist_info=DistInfo(device=device),
    )
    trainer.restore(resume)
    summary = trainer.run(stop_after=stop_after)
    seconds = trainer.elapsed
    curve = losses()
    save_encoder(out, encoder.eval(), mean=IMAGENET_MEAN, std=IMAGENET_STD,
                 source=_source(frames, config, curve, device))
    png = save_loss_curve(curve, out.with_suffix(".loss.png"),
                          title=f"MAE {config.arch} depth {encoder.arch.depth}, {config.image_size}px/{config.patch_size}, batch {config.batch_size}")
    logger.info("MAE: loss %.4f -> %.4f in %.0f s; wrote %s and %s", curve[0], curve[-1], seconds, out, png)
    return {"out": out, "loss_png": png, "losses": curve, "seconds": seconds, "frames": len(frames),
            "finished": summary["finished"], "device": str(device)}


__all__ = ["MAE", "MAEConfig", "MAELoss", "FrameSampler", "normalize_frames", "pretrain_mae", "save_loss_curve"]
