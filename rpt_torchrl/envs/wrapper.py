"""A TorchRL wrapper for dm_control *composer* environments."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from tensordict import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.libs.dm_control import DMControlWrapper

_NUMPY_TO_TORCH = {
    np.dtype(np.uint8): torch.uint8,
    np.dtype(np.bool_): torch.bool,
    np.dtype(np.int32): torch.int64,
    np.dtype(np.int64): torch.int64,
}


class ComposerWrapper(DMControlWrapper):
    """:class:`~torchrl.envs.DMControlWrapper` for ``dm_control.composer.Environment``.

    TorchRL's wrapper accepts only ``dm_control.rl.control.Environment`` and seeds through
    ``task._random``, which composer never reads (it draws from the environment's random
    state). This subclass accepts composer environments, seeds the state composer uses,
    casts float64 observations to float32, and writes each composer observable under a
    TorchRL key of your choice.

    Args:
        env: a ``dm_control.composer.Environment`` built with
            ``strip_singleton_obs_buffer_dim=True``.

    Keyword Args:
        key_map: composer observable name -> TorchRL key (nested keys allowed). Names not
            in the map are split on ``/`` (``"panda/joint_pos"`` -> ``("panda", "joint_pos")``).
        **kwargs: passed to :class:`~torchrl.envs.DMControlWrapper` (``device``, ...).
            ``from_pixels`` is not accepted: add camera observables to the composer task.

    Examples:
        >>> from rpt_torchrl.envs import make_env
        >>> env = make_env("pick", from_pixels=False)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "state"].shape
        torch.Size([3, 8])
    """

    def __init__(self, env=None, *, key_map: Mapping[str, NestedKey] | None = None, **kwargs):
        if kwargs.get("from_pixels"):
            raise ValueError(
                "from_pixels=True is not supported by ComposerWrapper: enable camera "
                "observables (observable.MJCFCamera) on the composer task instead."
            )
        self._key_map = dict(key_map or {})
        super().__init__(env=env, **kwargs)

    def _check_kwargs(self, kwargs: dict):
        from dm_control import composer

        env = kwargs.get("env")
        if not isinstance(env, composer.Environment):
            raise TypeError(
                f"env must be a dm_control.composer.Environment, got {type(env).__name__}; "
                "use torchrl.envs.DMControlWrapper for dm_control.suite environments."
            )

    def _build_env(self, env, _seed: int | None = None, **kwargs):
        self.from_pixels = False
        self.pixels_only = False
        return env

    def _torchrl_key(self, name: str) -> NestedKey:
        if name in self._key_map:
            return self._key_map[name]
        parts = tuple(name.split("/"))
        return parts if len(parts) > 1 else parts[0]

    def _make_specs(self, env) -> None:
        observation_spec = Composite(device=self.device)
        self._observation_layout = {}
        for name, array_spec in self._env.observation_spec().items():
            shape = torch.Size(array_spec.shape or (1,))
            dtype = _NUMPY_TO_TORCH.get(np.dtype(array_spec.dtype), torch.float32)
            if dtype is torch.uint8:
                spec = Bounded(0, 255, shape=shape, dtype=torch.uint8, device=self.device)
            elif dtype is torch.bool:
                spec = Categorical(2, shape=shape, dtype=torch.bool, device=self.device)
            else:
                spec = Unbounded(shape=shape, dtype=dtype, device=self.device)
            key = self._torchrl_key(name)
            observation_spec[key] = spec
            self._observation_layout[name] = (key, shape, dtype)
        self.observation_spec = observation_spec
        action = self._env.action_spec()
        self.action_spec = Bounded(
            low=torch.tensor(action.minimum, dtype=torch.float32),
            high=torch.tensor(action.maximum, dtype=torch.float32),
            shape=torch.Size(action.shape),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        done = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=done.clone(), terminated=done.clone(), truncated=done.clone(), device=self.device
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # Composer draws every episode's randomness from the environment's RandomState.
        self._env.random_state.seed(seed)

    def read_obs(self, observations: Mapping[str, np.ndarray]) -> dict:
        out: dict = {}
        for name, value in observations.items():
            key, shape, dtype = self._observation_layout[name]
            tensor = torch.from_numpy(np.array(value)).to(dtype).reshape(shape)
            node = out
            key = (key,) if isinstance(key, str) else key
            for part in key[:-1]:
                node = node.setdefault(part, {})
            node[key[-1]] = tensor
        return out

    def read_action(self, action: torch.Tensor) -> np.ndarray:
        array = action.detach().cpu().numpy().astype(np.float64)
        if not np.all(np.isfinite(array)):
            raise ValueError(
                f"action must be finite; got {array.tolist()}. The step was not taken and the "
                "environment is unchanged: fix the policy's output (NaN/inf) and step again."
            )
        return array

    def read_reward(self, reward):
        return torch.tensor([0.0 if reward is None else float(reward)], dtype=torch.float32)
