"""The sensorimotor Transformer of RPT: config, tokenizer, masks, trunk, masked model, chunk actor."""

from rpt_torchrl.models.actor import ActionChunkActor, StandardizedSquaredError, current_action_token
from rpt_torchrl.models.features import FEATURES_KEY, SensorimotorFeatures

from rpt_torchrl.models.config import MASKING_STRATEGIES, RPTConfig, parse_overrides
from rpt_torchrl.models.embodiment import (
    Embodiment,
    MultiEmbodimentTransformer,
    embodiment_config,
    embodiment_name,
    transfer_stems,
)
from rpt_torchrl.models.masking import MASK_SAMPLERS, causal_mask, modality_mask, timestep_mask, token_mask
from rpt_torchrl.models.freeze import parse_trainable, set_trainable
from rpt_torchrl.models.normalization import Standardizer
from rpt_torchrl.models.sensorimotor import (
    MASK_KEY,
    PREDICTION_KEY,
    TARGET_KEY,
    MaskedSensorimotorModel,
    SensorimotorTransformer,
)
from rpt_torchrl.models.tokenizer import SensorimotorTokenizer
from rpt_torchrl.models.transformer import Block, Trunk

__all__ = [
    "ActionChunkActor", "StandardizedSquaredError", "current_action_token", "FEATURES_KEY", "SensorimotorFeatures", "set_trainable", "parse_trainable",
    "MASKING_STRATEGIES", "MASK_SAMPLERS", "MASK_KEY", "PREDICTION_KEY", "TARGET_KEY",
    "RPTConfig", "parse_overrides", "Standardizer", "SensorimotorTokenizer", "Block", "Trunk",
    "SensorimotorTransformer", "MaskedSensorimotorModel",
    "Embodiment", "MultiEmbodimentTransformer", "embodiment_config", "embodiment_name", "transfer_stems",
    "token_mask", "timestep_mask", "modality_mask", "causal_mask",
]
