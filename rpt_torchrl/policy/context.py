"""``SensorimotorContext``: the window of past latents, states and actions the actor conditions on."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset

from rpt_torchrl.keys import (
    ACTION_KEY,
    CONTEXT_ACTION_KEY,
    CONTEXT_LATENT_KEY,
    CONTEXT_STATE_KEY,
    CONTEXT_VALID_KEY,
    LATENT_KEY,
    STATE_KEY,
)


class SensorimotorContext(Transform):
    """Keeps the last ``context_length`` steps of latents, states and actions in the observation.

    After each step (and reset) the observation holds, for the ``T = context_length`` steps
    ending at the current one: ``("context", "latent")`` ``[*B, T, n_cams, D]``,
    ``("context", "state")`` ``[*B, T, 8]``, ``("context", "action")`` ``[*B, T, 8]`` (the
    actions taken at those steps; the current step's entry is a zero placeholder, which the
    actor masks) and ``("context", "valid")`` bool ``[*B, T]`` (``False`` for the slots before
    the episode's first step, which hold zeros). This is RPT's inference loop: executed
    actions and new observations are fed back as context. The window travels in the
    tensordict, so the transform is stateless and works in any env, batched or not, and
    under collectors.

    Unlike :class:`~torchrl.envs.transforms.CatFrames` + :class:`~torchrl.envs.transforms.LastAction`,
    the actions are aligned with the step they were taken at and the padding is explicit.

    Args:
        context_length: ``T``, the model's context (``RPTConfig.context_length``).

    Keyword Args:
        latent_key, state_key, action_key: what to collect (latents come from
            :class:`~rpt_torchrl.vision.LatentVisionTransform`, placed before this transform).
        out_keys: the four context entries (latent, state, action, valid).

    Examples:
        >>> from rpt_torchrl.envs import make_env
        >>> env = make_env("pick", from_pixels=False, seed=0)
        >>> env.append_transform(SensorimotorContext(4, latent_key=None))  # doctest: +ELLIPSIS
        TransformedEnv(...)
        >>> td = env.rollout(3)
        >>> td["next", "context", "valid"][-1].tolist()
        [True, True, True, True]
        >>> bool((td["next", "context", "action"][1, -2] == td["action"][1]).all())
        True
    """

    def __init__(
        self,
        context_length: int,
        *,
        latent_key: NestedKey | None = LATENT_KEY,
        state_key: NestedKey = STATE_KEY,
        action_key: NestedKey = ACTION_KEY,
        out_keys: tuple[NestedKey, NestedKey, NestedKey, NestedKey] = (
            CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, CONTEXT_ACTION_KEY, CONTEXT_VALID_KEY),
    ) -> None:
        if context_length < 1:
            raise ValueError(f"context_length must be >= 1; got {context_length}.")
        self.context_length = int(context_length)
        self.latent_key, self.state_key, self.action_key = latent_key, state_key, action_key
        self.observation_pairs = [(k, o) for k, o in zip((latent_key, state_key), out_keys[:2]) if k is not None]
        self.context_action_key, self.valid_key = out_keys[2], out_keys[3]
        super().__init__(in_keys=[k for k, _ in self.observation_pairs],
                         out_keys=[o for _, o in self.observation_pairs] + list(out_keys[2:]))

    # -- the window -----------------------------------------------------------------------
    def _fresh(self, tensordict_reset: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """Contexts of episodes that start now: all padding except the current step."""
        out = {}
        for key, out_key in self.observation_pairs:
            obs = tensordict_reset.get(key)
            window = obs.new_zeros(*obs.shape[:tensordict_reset.batch_dims], self.context_length,
                                   *obs.shape[tensordict_reset.batch_dims:])
            window.select(tensordict_reset.batch_dims, -1).copy_(obs)
            out[out_key] = window
        spec = self.parent.full_action_spec[self.action_key]
        action = spec.zero()  # [*B, dim]: the spec already has the env's batch dims (zero(B) would repeat them)
        out[self.context_action_key] = action.new_zeros(*tensordict_reset.batch_size, self.context_length,
                                                        *action.shape[tensordict_reset.batch_dims:])
        valid = torch.zeros(*tensordict_reset.batch_size, self.context_length, dtype=torch.bool,
                            device=action.device)
        valid[..., -1] = True
        out[self.valid_key] = valid
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = self._fresh(tensordict_reset)
        reset = _get_reset(self.parent.reset_keys[0], tensordict) if tensordict is not None else None
        for key, value in fresh.items():
            previous = tensordict.get(key, None) if tensordict is not None else None
            if previous is not None and reset is not None and not reset.all():
                value = torch.where(reset.view(*reset.shape[:tensordict_reset.batch_dims],
                                               *[1] * (value.dim() - tensordict_reset.batch_dims)), value, previous)
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        dim = tensordict.batch_dims  # the time dimension of the window
        for key, out_key in self.observation_pairs:
            previous = tensordict.get(out_key)
            new = next_tensordict.get(key).unsqueeze(dim)
            next_tensordict.set(out_key, torch.cat([previous.narrow(dim, 1, self.context_length - 1), new], dim))
        previous = tensordict.get(self.context_action_key)
        taken = tensordict.get(self.action_key).unsqueeze(dim).to(previous.dtype)
        placeholder = torch.zeros_like(taken)
        if self.context_length == 1:
            actions = placeholder
        else:
            actions = torch.cat([previous.narrow(dim, 1, self.context_length - 2), taken, placeholder], dim)
        next_tensordict.set(self.context_action_key, actions)
        valid = tensordict.get(self.valid_key)
        next_tensordict.set(self.valid_key, torch.cat([valid.narrow(dim, 1, self.context_length - 1),
                                                       torch.ones_like(valid.narrow(dim, 0, 1))], dim))
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "SensorimotorContext builds contexts step by step in an env. For stored trajectories use "
            "rpt_torchrl.train.windows.context_windows, which builds the same windows (with the same padding)."
        )

    # -- specs ----------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        lead = observation_spec.shape
        for key, out_key in self.observation_pairs:
            spec = observation_spec[key]
            observation_spec[out_key] = Unbounded(
                shape=(*lead, self.context_length, *spec.shape[len(lead):]), dtype=spec.dtype, device=spec.device)
        action = self.parent.full_action_spec[self.action_key]
        observation_spec[self.context_action_key] = Unbounded(
            shape=(*lead, self.context_length, *action.shape[len(lead):]), dtype=action.dtype, device=action.device)
        observation_spec[self.valid_key] = Binary(
            n=self.context_length, shape=(*lead, self.context_length), dtype=torch.bool, device=action.device)
        return observation_spec
