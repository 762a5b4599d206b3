"""An "oracle" chunk actor from the scripted expert: checks the execution path without learning."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rpt_torchrl.expert import ScriptedExpert
from rpt_torchrl.expert.policy import _PRIVILEGED_INPUTS
from rpt_torchrl.keys import CHUNK_KEY, EPISODE_KEY, PRIVILEGED, STATE_KEY
from rpt_torchrl.keys import read_keys


class ExpertChunkOracle(TensorDictModuleBase):
    """Writes the expert's next ``chunk_size`` actions as a chunk, one expert plan per episode.

    A copy of the episode's planner is rolled ``chunk_size`` steps ahead from the current
    privileged poses; the real planner then advances by ``advance`` steps (the actions the
    executor will actually run, i.e. its ``replan_interval``). Driven through the same
    execution path as a learned actor, it must reach the expert's own success rate.

    Args:
        task: the task name.

    Keyword Args:
        chunk_size: actions per chunk. Defaults to ``16``.
        advance: actions executed per query (``MultiStepActorWrapper``'s ``replan_interval``;
            ``1`` under temporal ensembling). Defaults to ``chunk_size``.

    Raises:
        KeyError: at the call, naming an input the tensordict lacks.

    Examples:
        >>> from rpt_torchrl.policy import policy_env
        >>> env = policy_env("pick", encoder=None, context_length=4, episode_ids=range(1))
        >>> ExpertChunkOracle("pick", chunk_size=4)(env.reset())["vla_action", "chunk"].shape
        torch.Size([4, 8])
    """

    def __init__(self, task: str, *, chunk_size: int = 16, advance: int | None = None) -> None:
        super().__init__()
        self.expert = ScriptedExpert(task)
        self.chunk_size = int(chunk_size)
        self.advance = int(advance or chunk_size)
        self.in_keys = [STATE_KEY, EPISODE_KEY] + [(PRIVILEGED, k) for k in _PRIVILEGED_INPUTS]
        self.out_keys = [CHUNK_KEY]
        self._planners: dict[int, object] = {}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        read_keys(tensordict, self.in_keys, owner="ExpertChunkOracle",
                  fix="run it in policy_env(..., episode_ids=...), whose env writes privileged poses and episode ids")
        flat = tensordict.reshape(-1)
        chunks = torch.empty(flat.shape[0], self.chunk_size, 8)
        for b in range(flat.shape[0]):
            episode = int(flat[b].get(EPISODE_KEY))
            state = flat[b].get(STATE_KEY).numpy()
            privileged = {k: flat[b].get((PRIVILEGED, k)).numpy() for k in _PRIVILEGED_INPUTS}
            planner = self._planners.get(episode)
            if planner is None:
                planner = self._planners[episode] = copy.copy(self.expert._planner(0))
                planner.reset(privileged, state)
            ahead = copy.copy(planner)
            for i in range(self.chunk_size):
                chunks[b, i] = torch.as_tensor(ahead.act(privileged, state))
                if i + 1 == self.advance:
                    planner.__dict__.update(ahead.__dict__)
        tensordict.set(CHUNK_KEY, chunks.reshape(*tensordict.shape, self.chunk_size, 8))
        return tensordict
