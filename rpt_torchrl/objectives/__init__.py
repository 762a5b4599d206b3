"""Training objectives: RPT's masked prediction. Fine-tuning uses TorchRL's ``BCLoss``."""

from rpt_torchrl.objectives.masked_prediction import MaskedPredictionLoss

__all__ = ["MaskedPredictionLoss"]
