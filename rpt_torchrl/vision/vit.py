"""A Vision Transformer whose state-dict names are the timm / MAE names.

Checkpoints of MAE, MVP and timm ViTs load into :class:`ViTEncoder` key for key
(``cls_token``, ``pos_embed``, ``patch_embed.proj.*``, ``blocks.{i}.{norm1, attn.qkv,
attn.proj, norm2, mlp.fc1, mlp.fc2}.*``, ``norm.*``), so a silently renamed parameter is
impossible: loading is strict (see :mod:`rpt_torchrl.vision.checkpoint`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from rpt_torchrl.models.transformer import Block

POOLS = ("mean", "cls", "keypoints")


@dataclasses.dataclass(frozen=True)
class ViTArch:
    """The shape of a ViT: everything needed to rebuild it before loading weights.

    Attributes:
        embed_dim: token width ``D``.
        depth: number of Transformer blocks.
        num_heads: attention heads (``embed_dim`` must be divisible by it).
        image_size: side of the square input image in pixels.
        patch_size: side of a square patch in pixels (divides ``image_size``).
        mlp_ratio: hidden width of the block MLP over ``embed_dim``.
    """

    embed_dim: int
    depth: int
    num_heads: int
    image_size: int = 224
    patch_size: int = 16
    mlp_ratio: float = 4.0

    def __post_init__(self) -> None:
        for name in ("embed_dim", "depth", "num_heads", "image_size", "patch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name} must be a positive int; got {value!r}.")
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim={self.embed_dim} is not divisible by num_heads={self.num_heads}: pick heads that divide it."
            )
        if self.embed_dim % 4:
            raise ValueError(f"embed_dim={self.embed_dim} must be a multiple of 4 (2D sin-cos position embedding).")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"image_size={self.image_size} is not a multiple of patch_size={self.patch_size}: "
                "choose a patch size that divides the image size."
            )

    @property
    def grid_size(self) -> int:
        """Patches per image side."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        """Patch tokens per image (CLS excluded)."""
        return self.grid_size**2

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (``ViTArch(**arch.to_dict())`` rebuilds it)."""
        return dataclasses.asdict(self)


ARCHS: dict[str, ViTArch] = {
    "vit_tiny": ViTArch(embed_dim=192, depth=12, num_heads=3),
    "vit_small": ViTArch(embed_dim=384, depth=12, num_heads=12),  # MVP's ViT-S: 12 heads, not timm's 6
    "vit_base": ViTArch(embed_dim=768, depth=12, num_heads=12),
    "vit_large": ViTArch(embed_dim=1024, depth=24, num_heads=16),
}
"""The named architectures (patch 16, 224 px by default; override with ``from_name``)."""

HEADS_BY_DIM = {arch.embed_dim: arch.num_heads for arch in ARCHS.values()}
"""Heads of the named architectures by width: what a checkpoint's shapes cannot tell."""


def sincos_pos_embed(embed_dim: int, grid_size: int, *, cls_token: bool = True) -> torch.Tensor:
    """MAE's fixed 2D sin-cos position embedding, ``[1 + grid_size**2, embed_dim]`` with CLS.

    Half of the channels encode the row, half the column (as ``get_2d_sincos_pos_embed`` in
    the MAE code); the CLS row is zeros.

    Examples:
        >>> sincos_pos_embed(8, 2).shape
        torch.Size([5, 8])
    """

    def one_dim(dim: int, pos: torch.Tensor) -> torch.Tensor:
        omega = torch.arange(dim // 2, dtype=torch.float64) / (dim / 2.0)
        omega = 1.0 / 10000**omega
        out = pos.reshape(-1, 1).double() * omega.reshape(1, -1)  # [M, dim/2]
        return torch.cat([out.sin(), out.cos()], dim=1)

    coords = torch.arange(grid_size, dtype=torch.float64)
    grid_w, grid_h = torch.meshgrid(coords, coords, indexing="xy")  # as np.meshgrid(grid_w, grid_h)
    emb = torch.cat([one_dim(embed_dim // 2, grid_w), one_dim(embed_dim // 2, grid_h)], dim=1)
    if cls_token:
        emb = torch.cat([torch.zeros(1, embed_dim, dtype=torch.float64), emb], dim=0)
    return emb.float()


class PatchEmbed(nn.Module):
    """Non-overlapping patches by a strided convolution: ``[B, 3, H, W] -> [B, N, D]``."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


def init_weights(module: nn.Module) -> None:
    """MAE's initialisation: xavier-uniform linear layers with zero bias, unit LayerNorms."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class ViTEncoder(nn.Module):
    """A ViT image encoder with timm / MAE parameter names; ``encoder(x)`` is ``[B, D]``.

    The input is a normalized float image batch ``[B, 3, H, W]`` (RGB in ``[0, 1]``, then
    ImageNet mean/std; :class:`~rpt_torchrl.vision.LatentVisionTransform` does this from
    uint8 camera frames). ``pool="mean"`` returns the mean of the normed patch tokens (RPT),
    ``pool="cls"`` the normed CLS token (MVP's own code), ``pool="keypoints"`` the spatial
    soft-argmax of every channel over the patch grid (:func:`spatial_soft_argmax`, ``[B, 2D]``:
    where each feature fires, not only how much — a departure from the paper for small, low
    resolution encoders whose mean-pooled latent loses the objects' positions).

    Keyword Args:
        embed_dim: token width ``D``.
        depth: Transformer blocks.
        num_heads: attention heads.
        image_size: input side in pixels.
        patch_size: patch side in pixels.
        mlp_ratio: MLP hidden width over ``embed_dim``.
        pool: ``"mean"``, ``"cls"`` or ``"keypoints"``.

    .. note:: ``pos_embed`` is MAE's fixed 2D sin-cos table (a parameter that does not
        train, as in MAE), so an encoder is tied to one ``image_size``: resize the images
        (the transform does), do not feed another size.

    Examples:
        >>> encoder = ViTEncoder(embed_dim=64, depth=2, num_heads=4, image_size=32, patch_size=8)
        >>> encoder(torch.randn(5, 3, 32, 32)).shape
        torch.Size([5, 64])
        >>> encoder.forward_tokens(torch.randn(5, 3, 32, 32)).shape  # CLS + 16 patches
        torch.Size([5, 17, 64])
        >>> ViTEncoder(embed_dim=64, depth=2, num_heads=4, image_size=32, patch_size=8, pool="keypoints").latent_dim
        128
        >>> ViTEncoder.from_name("vit_small").arch.num_heads
        12
    """

    def __init__(
        self,
        *,
        embed_dim: int,
        depth: int,
        num_heads: int,
        image_size: int = 224,
        patch_size: int = 16,
        mlp_ratio: float = 4.0,
        pool: str = "mean",
    ) -> None:
        super().__init__()
        if pool not in POOLS:
            raise ValueError(f"pool={pool!r} is unknown; allowed: {list(POOLS)} (mean: RPT, cls: MVP, "
                             "keypoints: spatial soft-argmax).")
        self.arch = ViTArch(embed_dim, depth, num_heads, image_size, patch_size, mlp_ratio)
        self.pool = pool
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(
            sincos_pos_embed(embed_dim, self.arch.grid_size).unsqueeze(0), requires_grad=False
        )  # [1, 1 + N, D], fixed
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio, eps=1e-6) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.reset_parameters()

    @classmethod
    def from_name(
        cls, name: str, *, image_size: int = 224, patch_size: int | None = None, pool: str = "mean"
    ) -> ViTEncoder:
        """A named architecture (``vit_tiny``, ``vit_small``, ``vit_base``, ``vit_large``), randomly initialised.

        Args:
            name: a key of :data:`ARCHS`.

        Keyword Args:
            image_size: input side in pixels.
            patch_size: patch side; ``None`` keeps 16.
            pool: ``"mean"``, ``"cls"`` or ``"keypoints"``.
        """
        if name not in ARCHS:
            raise ValueError(f"arch {name!r} is unknown; allowed: {sorted(ARCHS)}.")
        base = ARCHS[name]
        return cls(
            embed_dim=base.embed_dim,
            depth=base.depth,
            num_heads=base.num_heads,
            image_size=image_size,
            patch_size=base.patch_size if patch_size is None else patch_size,
            mlp_ratio=base.mlp_ratio,
            pool=pool,
        )

    @classmethod
    def from_arch(cls, arch: ViTArch | dict, *, pool: str = "mean") -> ViTEncoder:
        """Rebuilds an encoder of the shape ``arch`` (a :class:`ViTArch` or its ``to_dict()``)."""
        if isinstance(arch, dict):
            arch = ViTArch(**arch)
        return cls(**arch.to_dict(), pool=pool)

    def reset_parameters(self) -> None:
        """MAE's initialisation (patch projection as a linear layer, CLS ~ N(0, 0.02))."""
        self.apply(init_weights)
        w = self.patch_embed.proj.weight
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.patch_embed.proj.bias)
        nn.init.normal_(self.cls_token, std=0.02)
        with torch.no_grad():
            self.pos_embed.copy_(sincos_pos_embed(self.embed_dim, self.arch.grid_size).unsqueeze(0))

    @property
    def embed_dim(self) -> int:
        """Latent width ``D``."""
        return self.arch.embed_dim

    @property
    def latent_dim(self) -> int:
        """Width of ``encoder(x)``: ``D``, or ``2 D`` with ``pool="keypoints"``."""
        return 2 * self.embed_dim if self.pool == "keypoints" else self.embed_dim

    @property
    def image_size(self) -> int:
        """Input side in pixels."""
        return self.arch.image_size

    def _check_input(self, x: torch.Tensor) -> None:
        size = self.arch.image_size
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[-2:] != (size, size):
            raise ValueError(
                f"ViTEncoder expects normalized images [B, 3, {size}, {size}]; got {list(x.shape)}. "
                "Resize to the encoder's image_size (LatentVisionTransform does it) and put channels first."
            )

    def embed_patches(self, x: torch.Tensor) -> torch.Tensor:
        """Patch tokens with their position embedding, no CLS: ``[B, N, D]``."""
        self._check_input(x)
        return self.patch_embed(x) + self.pos_embed[:, 1:]

    def _run_blocks(self, patches: torch.Tensor) -> torch.Tensor:
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(patches.shape[0], -1, -1)
        x = torch.cat([cls, patches], dim=1)  # [B, 1 + K, D]
        for block in self.blocks:
            x = block(x)
        return self.norm(x)

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """All normed output tokens, CLS first: ``[B, 1 + N, D]``."""
        return self._run_blocks(self.embed_patches(x))

    def forward_visible(self, x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """Runs on a subset of patch tokens only (MAE's visible tokens).

        Args:
            x: images ``[B, 3, H, W]``.
            keep: patch indices ``[B, K]`` (int64, each in ``[0, N)``) to keep, per image.

        Returns:
            Normed tokens ``[B, 1 + K, D]``: CLS, then the kept patches in ``keep`` order.
        """
        patches = self.embed_patches(x)  # [B, N, D]
        visible = torch.gather(patches, 1, keep.unsqueeze(-1).expand(-1, -1, patches.shape[-1]))
        return self._run_blocks(visible)

    def pool_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[B, 1 + N, D] -> [B, latent_dim]`` by this encoder's ``pool``."""
        if self.pool == "mean":
            return tokens[:, 1:].mean(1)
        if self.pool == "cls":
            return tokens[:, 0]
        return spatial_soft_argmax(tokens[:, 1:], self.arch.grid_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool_tokens(self.forward_tokens(x))

    def extra_repr(self) -> str:
        a = self.arch
        return (
            f"embed_dim={a.embed_dim}, depth={a.depth}, num_heads={a.num_heads}, image_size={a.image_size}, "
            f"patch_size={a.patch_size}, pool={self.pool!r}"
        )


def spatial_soft_argmax(patches: torch.Tensor, grid_size: int, *, temperature: float = 1.0) -> torch.Tensor:
    """Where each channel fires on the patch grid: ``[B, g*g, D] -> [B, 2 D]``.

    Each channel is standardized over the patches of its image, turned into a softmax
    distribution over them (``temperature`` scales the standardized values), and reduced to its
    expected (row, column) in ``[-1, 1]`` — the parameter-free "spatial soft-argmax" keypoints of
    Levine et al. (2016), here over frozen ViT tokens. Output order: channel 0's (row, col),
    channel 1's, ...

    Args:
        patches: patch tokens in row-major grid order, ``[B, g*g, D]``.
        grid_size: ``g``.

    Keyword Args:
        temperature: softmax temperature over the standardized channel values.

    Examples:
        >>> patches = torch.zeros(1, 4, 2)
        >>> patches[0, 3, 0] = 10.0  # channel 0 fires at row 1, column 1 (the +1, +1 corner) of a 2x2 grid
        >>> spatial_soft_argmax(patches, 2).view(2, 2)  # soft: the other patches keep some weight
        tensor([[0.6150, 0.6150],
                [0.0000, 0.0000]])
    """
    if patches.ndim != 3 or patches.shape[1] != grid_size * grid_size:
        raise ValueError(f"patches must be [B, {grid_size * grid_size}, D] for grid_size={grid_size}; "
                         f"got {list(patches.shape)}.")
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0; got {temperature}.")
    mean = patches.mean(1, keepdim=True)
    std = patches.std(1, keepdim=True)
    weights = ((patches - mean) / (std + 1e-6) / temperature).softmax(1)  # [B, N, D], sums to 1 over N
    axis = torch.linspace(-1.0, 1.0, grid_size, dtype=patches.dtype, device=patches.device)
    coords = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)  # [N, (row, col)]
    return torch.einsum("bnd,nk->bdk", weights, coords).flatten(1)


def num_params(module: nn.Module) -> int:
    """Parameters of a module (trainable or not)."""
    return sum(p.numel() for p in module.parameters())
