"""Training: the one loop (:func:`fit` / :class:`Trainer`), its optimizer recipe, and masked sensorimotor pre-training."""

from rpt_torchrl.train.checkpoint import CheckpointError, load_checkpoint, save_atomic
from rpt_torchrl.train.distributed import DistInfo, init_distributed
from rpt_torchrl.train.loop import TrainConfig, Trainer, Update, fit
from rpt_torchrl.train.optim import make_optimizer, make_scheduler, param_groups, warmup_cosine
from rpt_torchrl.train.pretrain import load_pretrained, pretrain

__all__ = ["CheckpointError", "DistInfo", "TrainConfig", "Trainer", "Update", "fit", "init_distributed",
           "load_checkpoint", "load_pretrained", "make_optimizer", "make_scheduler", "param_groups", "pretrain",
           "save_atomic", "warmup_cosine"]
