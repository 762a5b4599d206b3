"""Named recipes: how a published dataset's features map onto our state, action and cameras.

``berkeley_rpt`` is the paper's own data as published in LeRobot format (the Open X-Embodiment
port of ``berkeley_rpt_converted_externally_to_rlds``): 908 episodes of a Franka at 30 Hz, one
``hand_image`` camera of 480 × 640, a state of 7 joint positions and a binary gripper
(1 closed, 0 open), actions of 7 delta joint positions and a binary gripper. Ours are absolute
joint targets and a gripper opening in metres at 10 Hz, so the recipe

- keeps the 30 Hz frames nearest to each 10 Hz step (:func:`~rpt_torchrl.data.convert.frame_selection`);
- takes as each step's joint targets the joint positions of the next kept step (the last step:
  its own positions plus the recorded deltas up to the episode's end);
- turns the binary gripper, of the state and of the action, into our opening: open is
  ``GRIPPER_OPEN`` (0.08 m, the Franka's stroke), closed is 0.

Download it on a machine with a network (this project never downloads at run time), then
import it::

    pip install -U "huggingface_hub[cli]"
    hf download lerobot/berkeley_rpt --repo-type dataset --local-dir ~/data/berkeley_rpt
    rpt-torchrl import --lerobot ~/data/berkeley_rpt --recipe berkeley_rpt --out data/berkeley_rpt
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

__all__ = ["RECIPES", "Recipe"]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """A named mapping of a published dataset onto our rows.

    Attributes:
        name: the ``--recipe`` name.
        cameras: ``{our camera: feature}``.
        state: features concatenated into the source state.
        action: features concatenated into the source action.
        camera_size: ``(height, width)`` the cameras must have (``None``: any).
        state_dim: the source state's width.
        action_dim: the source action's width.
        convert: ``(state [n, ds], action [n, da], kept, actions) -> (state [m, 8], action [m, 8])``:
            our state and action at the kept frames (see ``frame_selection``).
        download: what a user downloads, and how.
    """

    name: str
    cameras: dict[str, str]
    state: tuple[str, ...]
    action: tuple[str, ...]
    camera_size: tuple[int, int] | None
    state_dim: int
    action_dim: int
    convert: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    download: str

    def __post_init__(self) -> None:
        if not self.cameras or not self.state or not self.action:
            raise ValueError(f"recipe {self.name!r} must name cameras, state and action features.")
        if self.state_dim < 1 or self.action_dim < 1:
            raise ValueError(f"recipe {self.name!r}: state_dim and action_dim must be positive.")


def _opening(closed: np.ndarray) -> np.ndarray:
    """Our gripper opening (m) from a binary gripper (1 closed, 0 open)."""
    from rpt_torchrl.envs.robot import GRIPPER_OPEN

    return np.where(closed > 0.5, 0.0, GRIPPER_OPEN)


def berkeley_rpt(state: np.ndarray, action: np.ndarray, kept: np.ndarray,
                 actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``berkeley_rpt``'s 30 Hz joint positions + binary gripper and delta actions as our 10 Hz state and targets.

    Examples:
        >>> q = np.arange(7)[None] + np.arange(7)[:, None] * 0.1  # 7 frames, joints moving 0.1 a frame
        >>> state = np.concatenate([q, np.zeros((7, 1))], 1)  # gripper open
        >>> action = np.concatenate([np.full((7, 7), 0.1), np.ones((7, 1))], 1)  # deltas, close
        >>> ours_state, ours_action = berkeley_rpt(state, action, np.array([0, 3, 6]), np.array([2, 5, 6]))
        >>> ours_action[:, 0].round(2).tolist(), ours_state[:, 7].tolist(), ours_action[:, 7].tolist()
        ([0.3, 0.6, 0.7], [0.08, 0.08, 0.08], [0.0, 0.0, 0.0])
    """
    q = state[:, :7]
    targets = np.empty((len(kept), 7))
    targets[:-1] = q[kept[1:]]
    targets[-1] = q[kept[-1]] + action[kept[-1] : actions[-1] + 1, :7].sum(0)
    ours_state = np.concatenate([q[kept], _opening(state[kept, 7])[:, None]], 1)
    ours_action = np.concatenate([targets, _opening(action[actions, 7])[:, None]], 1)
    return ours_state, ours_action


RECIPES: dict[str, Recipe] = {
    "berkeley_rpt": Recipe(
        name="berkeley_rpt",
        cameras={"hand": "observation.images.hand_image"},
        state=("observation.state",),
        action=("action",),
        camera_size=(480, 640),
        state_dim=8,
        action_dim=8,
        convert=berkeley_rpt,
        download="hf download lerobot/berkeley_rpt --repo-type dataset --local-dir DIR (pip install huggingface_hub)",
    ),
}
"""The ``--recipe`` names."""
