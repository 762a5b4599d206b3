"""``EpisodeSeeder``: gives every episode an id and a layout that is a function of it."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded
from torchrl.envs import Transform

from rpt_torchrl.keys import EPISODE_KEY


class EpisodeSeeder(Transform):
    """Seeds each reset with ``seed + id`` for the next id of ``episode_ids`` and writes the id.

    Collection uses it so that episode ``i`` always has the same object layout whichever
    worker runs it, and so that an interrupted collection can resume with exactly the ids it
    is missing. When the ids run out, the next ones are negative (``-1, -2, ...``): those
    episodes are surplus and are never stored.

    Args:
        episode_ids: the ids this env runs, in order (any iterable, may be infinite).

    Keyword Args:
        seed: base seed; episode ``i`` resets the env's random state with ``seed + i``.
        episode_key: where the id is written (``"episode"``), on reset and on every step.
        episodes_per_layout: episode ``i`` is seeded ``seed + i // episodes_per_layout``, so
            consecutive ids share a layout (the groups of group-relative RL advantages). Defaults to
            ``1``: every episode its own layout.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from rpt_torchrl.envs import make_env
        >>> env = make_env("pick", from_pixels=False)
        >>> env = env.append_transform(EpisodeSeeder([7, 9], seed=100))
        >>> int(env.reset()["episode"]), int(env.reset()["episode"])
        (7, 9)
    """

    def __init__(self, episode_ids: Iterable[int], *, seed: int = 0, episode_key=EPISODE_KEY,
                 episodes_per_layout: int = 1) -> None:
        if isinstance(episodes_per_layout, bool) or not isinstance(episodes_per_layout, int) or episodes_per_layout < 1:
            raise ValueError(f"episodes_per_layout must be a positive int; got {episodes_per_layout!r}.")
        super().__init__(in_keys=[], out_keys=[episode_key])
        self._ids: Iterator[int] = iter(episode_ids)
        self.seed = int(seed)
        self.episodes_per_layout = episodes_per_layout
        self.episode_key = episode_key
        self._surplus = 0
        self._current = -1

    def _next_id(self) -> int:
        try:
            return int(next(self._ids))
        except StopIteration:
            self._surplus -= 1
            return self._surplus

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        self._current = self._next_id()
        if self._current >= 0:
            self.parent.base_env.set_seed(self.seed + self._current // self.episodes_per_layout)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(self.episode_key, torch.tensor(self._current, dtype=torch.int64))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.episode_key, torch.tensor(self._current, dtype=torch.int64))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.episode_key] = Unbounded(shape=(), dtype=torch.int64, device=observation_spec.device)
        return observation_spec
