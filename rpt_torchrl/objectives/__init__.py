"""Training objectives: RPT's masked prediction (one robot, or several in a batch). Fine-tuning uses TorchRL's ``BCLoss``."""

from rpt_torchrl.objectives.masked_prediction import MaskedPredictionLoss
from rpt_torchrl.objectives.mixed_embodiment import MixedEmbodimentLoss

__all__ = ["MaskedPredictionLoss", "MixedEmbodimentLoss"]
