"""The scripted expert as a TorchRL policy."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rpt_torchrl.expert.kinematics import FrankaKinematics
from rpt_torchrl.expert.planner import ExpertNoise, PickPlacePlanner
from rpt_torchrl.keys import ACTION_KEY, PRIVILEGED, STATE_KEY, read_keys

_PRIVILEGED_INPUTS = ("object_pos", "object_quat", "object_size", "target", "goal_pos")


class ScriptedExpert(TensorDictModuleBase):
    """Pick-and-place expert for the RPT tasks, from privileged object poses.

    Pinocchio IK on the package's Franka model, top-down grasps planned from the privileged
    poses, min-jerk waypoints, absolute joint-position actions at 10 Hz. Works on unbatched
    and batched tensordicts (``SerialEnv``/``ParallelEnv``/collectors): one planner per batch
    element, restarted wherever ``is_init`` is set (add :class:`~torchrl.envs.InitTracker`
    to the env; :func:`~rpt_torchrl.envs.make_env` already does).

    Args:
        task: ``pick``, ``bin_pick``, ``stack`` or ``destack``.

    Keyword Args:
        noise: demonstration diversity (pose noise, timing jitter); none by default.
        seed: seed of the noise draws.
        state_key, action_key, privileged_key, init_key: TensorDict keys.
        episode_key: where an episode id may be found (collection writes one); when present,
            each episode's noise is drawn from ``RandomState([seed, episode])``, so a
            demonstration is a function of the seed and its episode id alone. It is in
            ``in_keys`` but optional (absent: the noise comes from one stream seeded ``seed``);
            ``None`` never reads it.

    Examples:
        >>> from rpt_torchrl.envs import make_env
        >>> from rpt_torchrl.expert import ScriptedExpert
        >>> env = make_env("pick", from_pixels=False, seed=0)
        >>> td = env.rollout(60, ScriptedExpert("pick"))
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(
        self,
        task: str,
        *,
        noise: ExpertNoise | None = None,
        seed: int | None = None,
        state_key=STATE_KEY,
        action_key=ACTION_KEY,
        privileged_key=PRIVILEGED,
        init_key="is_init",
        episode_key="episode",
    ) -> None:
        super().__init__()
        self.task = task
        self.noise = noise if noise is not None else ExpertNoise()
        self.random = np.random.RandomState(seed)
        self.kinematics = FrankaKinematics()
        self.state_key = state_key
        self.action_key = action_key
        self.privileged_key = privileged_key
        self.init_key = init_key
        self.episode_key = episode_key
        self.seed = seed
        self._required_keys = [state_key, init_key] + [(privileged_key, k) for k in _PRIVILEGED_INPUTS]
        self.in_keys = self._required_keys + ([episode_key] if episode_key is not None else [])
        self.out_keys = [action_key]
        self._planners: list[PickPlacePlanner] = []
        PickPlacePlanner(task, kinematics=self.kinematics)  # validates the task name now

    def _planner(self, index: int) -> PickPlacePlanner:
        while len(self._planners) <= index:
            self._planners.append(
                PickPlacePlanner(self.task, noise=self.noise, random_state=self.random, kinematics=self.kinematics)
            )
        return self._planners[index]

    def reset(self) -> None:
        """Forgets all episodes in progress."""
        self._planners.clear()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.init_key not in tensordict.keys(True):
            raise KeyError(
                f"ScriptedExpert needs {self.init_key!r} to know where episodes start: append "
                "torchrl.envs.InitTracker() to the environment (make_env does this)."
            )
        flat = tensordict.reshape(-1)
        state, is_init, *poses = read_keys(flat, self._required_keys, owner="ScriptedExpert",
                                           fix="run it on a make_env environment, which has the state and privileged poses")
        state = state.detach().cpu().numpy()
        is_init = is_init.reshape(-1).cpu().numpy()
        privileged = [{k: p[b].cpu().numpy() for k, p in zip(_PRIVILEGED_INPUTS, poses)} for b in range(flat.shape[0])]
        episode = flat.get(self.episode_key, None) if self.episode_key is not None else None
        episode = episode.reshape(-1).cpu().numpy() if episode is not None else None
        actions = np.empty((flat.shape[0], 8), dtype=np.float32)
        for b in range(flat.shape[0]):
            planner = self._planner(b)
            obs = privileged[b]
            if is_init[b]:
                if episode is not None:
                    planner.random = np.random.RandomState([self.seed or 0, int(episode[b])])
                planner.reset(obs, state[b])
            actions[b] = planner.act(obs, state[b])
        action = torch.from_numpy(actions).reshape(*tensordict.shape, 8)
        tensordict.set(self.action_key, action.to(tensordict.device or "cpu"))
        return tensordict


def make_expert(task: str, *, noise: ExpertNoise | None = None, seed: int | None = None) -> TensorDictModuleBase:
    """The scripted expert of ``task``: :class:`ScriptedExpert` (Franka) or :class:`~rpt_torchrl.expert.AlohaExpert`.

    Examples:
        >>> type(make_expert("pick")).__name__, type(make_expert("aloha_insertion")).__name__
        ('ScriptedExpert', 'AlohaExpert')
    """
    from rpt_torchrl.envs.aloha import ALOHA_TASKS

    if task in ALOHA_TASKS:
        from rpt_torchrl.expert.aloha import AlohaExpert

        return AlohaExpert(task, noise=noise, seed=seed)
    return ScriptedExpert(task, noise=noise, seed=seed)
