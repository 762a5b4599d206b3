"""Training loops: masked sensorimotor pre-training (and, with it, the shared loop machinery)."""

from rpt_torchrl.train.checkpoint import CheckpointError, load_checkpoint, save_atomic
from rpt_torchrl.train.distributed import DistInfo, init_distributed
from rpt_torchrl.train.loop import TrainConfig, fit, warmup_cosine
from rpt_torchrl.train.pretrain import load_pretrained, pretrain

__all__ = ["CheckpointError", "DistInfo", "TrainConfig", "fit", "init_distributed", "load_checkpoint",
           "load_pretrained", "pretrain", "save_atomic", "warmup_cosine"]
