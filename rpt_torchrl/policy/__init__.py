"""Running an actor in the env: context windows, execution wrappers, the expert oracle."""

from rpt_torchrl.policy.context import SensorimotorContext
from rpt_torchrl.policy.ensemble import TemporalEnsembleWrapper, ensemble_weights
from rpt_torchrl.policy.oracle import ExpertChunkOracle
from rpt_torchrl.policy.recipe import batched_policy_env, frame_schedule_for, make_policy, policy_env

__all__ = ["ExpertChunkOracle", "SensorimotorContext", "TemporalEnsembleWrapper", "batched_policy_env",
           "ensemble_weights", "frame_schedule_for", "make_policy", "policy_env"]
