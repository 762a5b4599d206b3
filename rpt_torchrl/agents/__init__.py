"""RPT inside other TorchRL agents: the pre-trained trunk as features for TorchRL objectives."""

from rpt_torchrl.agents.td3bc import (
    AGENT_OBS_KEY,
    ObservationFeatures,
    env_policy,
    make_td3bc,
    offline_transitions,
    train_td3bc,
)

__all__ = ["AGENT_OBS_KEY", "ObservationFeatures", "env_policy", "make_td3bc", "offline_transitions", "train_td3bc"]
