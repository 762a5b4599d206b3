"""Frozen visual encoders: a timm-named ViT, MVP checkpoints, in-domain MAE, latents for TorchRL.

``ViTEncoder`` (timm/MAE parameter names) -> ``load_mvp_encoder`` / ``load_encoder`` (strict,
local files only) or ``pretrain_mae`` (in-domain MAE on our datasets) -> ``LatentVisionTransform``
(a TorchRL ``Compose`` recipe: uint8 camera frames to one latent token per camera) ->
``encode_dataset`` (latents written once, so training never runs the ViT).
"""

from rpt_torchrl.vision.checkpoint import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    CheckpointError,
    clean_state_dict,
    infer_arch,
    load_encoder,
    load_encoder_file,
    load_mvp_encoder,
    save_encoder,
)
from rpt_torchrl.vision.encode import encode_dataset
from rpt_torchrl.vision.mae import MAE, FrameSampler, MAEConfig, normalize_frames, pretrain_mae
from rpt_torchrl.vision.probe import linear_probe, probe_dataset
from rpt_torchrl.vision.transform import LatentVisionTransform
from rpt_torchrl.vision.vit import ARCHS, ViTArch, ViTEncoder

__all__ = [
    "ARCHS",
    "ViTArch",
    "ViTEncoder",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "CheckpointError",
    "clean_state_dict",
    "infer_arch",
    "load_encoder",
    "load_encoder_file",
    "load_mvp_encoder",
    "save_encoder",
    "MAE",
    "MAEConfig",
    "FrameSampler",
    "normalize_frames",
    "pretrain_mae",
    "LatentVisionTransform",
    "encode_dataset",
    "linear_probe",
    "probe_dataset",
]
