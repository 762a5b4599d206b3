"""The TensorDict keys and dimensions shared by every piece of rpt_torchrl.

One source of truth: components take their keys as arguments and default to these.
"""

from __future__ import annotations

CAMERAS: tuple[str, ...] = ("hand", "left", "right")
"""Camera names, in the fixed order used for latent tokens."""

STATE_DIM = 8
"""7 joint positions + gripper opening (m)."""
ACTION_DIM = 8
"""7 absolute target joint positions (rad) + gripper opening command (m), at 10 Hz."""
CONTROL_HZ = 10

OBSERVATION = "observation"
IMAGE_KEY = (OBSERVATION, "image")
STATE_KEY = (OBSERVATION, "state")
LATENT_KEY = (OBSERVATION, "latent")
ACTION_KEY = "action"
CHUNK_KEY = ("vla_action", "chunk")
ACTION_IS_PAD_KEY = "action_is_pad"
EPISODE_KEY = "episode"
SUCCESS_KEY = "success"
PRIVILEGED = "privileged"


CONTEXT = "context"
"""Root of the context window the actor reads: ``(CONTEXT, "latent"|"state"|"action"|"valid")``,
each ``[*B, T, …]`` with ``T`` past steps ending at the current one."""
CONTEXT_LATENT_KEY = (CONTEXT, "latent")
CONTEXT_STATE_KEY = (CONTEXT, "state")
CONTEXT_ACTION_KEY = (CONTEXT, "action")
CONTEXT_VALID_KEY = (CONTEXT, "valid")


def image_key(camera: str) -> tuple[str, str, str]:
    """The key of one camera's image, e.g. ``("observation", "image", "hand")``."""
    return (*IMAGE_KEY, camera)
