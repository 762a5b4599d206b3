"""Group-relative advantages over episodes that share a layout: GRPO's baseline instead of a critic.

With a success-only reward, the largest source of variance in an episode's outcome is its layout:
some are easy, some hard. GAE's critic has to learn that from sparse returns first. A
group-relative advantage needs no critic: ``G`` episodes run on the same layout
(:class:`~rpt_torchrl.data.EpisodeSeeder`'s ``episodes_per_layout``), each episode's success is
compared with its group's (``(s - mean) / std``), and that advantage goes to every step of it.
Groups that all succeed or all fail carry no signal and are dropped (DAPO's dynamic sampling).
This is the outcome-reward recipe of SimpleVLA-RL, and TorchRL's
:class:`~torchrl.objectives.llm.MCAdvantage` computes it; :class:`GroupRelativeAdvantage` only
assembles whole episodes out of collector batches for it, since an episode may span two batches.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.llm import MCAdvantage

from rpt_torchrl.keys import EPISODE_KEY

LAYOUT_KEY: NestedKey = "layout"
"""The group an episode belongs to: ``episode // group_size``, the index of its layout."""


class GroupRelativeAdvantage:
    """Collector batches in, the steps of complete layout groups out, with their ``"advantage"``.

    Feed it every batch ``[workers, T]`` a collector yields, in order. Steps of an episode that is
    still running are held until it ends; an ended episode waits until its group's ``group_size``
    episodes have all ended. The steps of the groups completed by this batch come back flat
    ``[N]`` (episodes whole, groups whole), or ``None`` if none completed. An episode held over
    from an earlier batch was sampled by an earlier policy; PPO's ratio against its recorded
    log-probability accounts for that.

    Args:
        group_size: episodes per layout (the env's ``episodes_per_layout``).

    Keyword Args:
        episode_key: the episode id (:class:`~rpt_torchrl.data.EpisodeSeeder`'s). Defaults to ``"episode"``.
        reward_key: the success reward (1 at the step of success, 0 elsewhere: an episode's largest
            reward is its success). Defaults to ``("next", "reward")``.
        done_key: where episodes end. Defaults to ``("next", "done")``.
        advantage_key: where the advantage goes. Defaults to ``"advantage"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> def steps(ids, rewards, dones):
        ...     shape = (1, len(ids))
        ...     return TensorDict({"episode": torch.tensor([ids]),
        ...                        "next": {"reward": torch.tensor([rewards]).reshape(*shape, 1),
        ...                                 "done": torch.tensor([dones]).reshape(*shape, 1)}}, shape)
        >>> grouped = GroupRelativeAdvantage(2)
        >>> grouped(steps([0, 0, 1], [0.0, 1.0, 0.0], [False, True, False])) is None  # episode 1 runs on
        True
        >>> out = grouped(steps([1, 2], [0.0, 0.0], [True, False]))  # episodes 0 and 1 (layout 0) complete
        >>> out["episode"].tolist(), [round(a, 3) for a in out["advantage"].squeeze(-1).tolist()]
        ([0, 0, 1, 1], [0.707, 0.707, -0.707, -0.707])
        >>> grouped.pending_episodes, grouped.stats["dropped_groups"]
        (1, 0)
    """

    def __init__(self, group_size: int, *, episode_key: NestedKey = EPISODE_KEY,
                 reward_key: NestedKey = ("next", "reward"), done_key: NestedKey = ("next", "done"),
                 advantage_key: NestedKey = "advantage") -> None:
        if isinstance(group_size, bool) or not isinstance(group_size, int) or group_size < 2:
            raise ValueError(f"group_size must be an int >= 2 (a group's std needs two episodes); got {group_size!r}.")
        self.group_size = group_size
        self.episode_key, self.done_key = episode_key, done_key
        # Exclusive bounds on the group's mean success: all-failed and all-succeeded groups are dropped.
        self.advantage = MCAdvantage(grpo_size=group_size, prompt_key=LAYOUT_KEY, rewards_key=reward_key,
                                     advantage_key=advantage_key, done_key=done_key, trajectory_return="max",
                                     keep_return_bounds=(0.0, 1.0))
        self._running: dict[int, list[TensorDictBase]] = {}

    @property
    def pending_episodes(self) -> int:
        """Episodes held: still running, or ended and waiting for their group."""
        return len(self._running) + self.advantage.queued_trajectories

    @property
    def stats(self) -> dict[str, int]:
        """Groups completed so far: ``written_groups`` (trained on) and ``dropped_groups`` (no signal)."""
        stats = self.advantage.get_stats()
        return {"written_groups": int(stats["written_groups"]), "dropped_groups": int(stats["dropped_groups"])}

    def __call__(self, batch: TensorDictBase) -> TensorDictBase | None:
        if batch.ndim != 2:
            raise ValueError("GroupRelativeAdvantage takes a collector batch [workers, T]; "
                             f"got shape {tuple(batch.shape)}.")
        ids = batch.get(self.episode_key).reshape(batch.shape)
        done = batch.get(self.done_key).reshape(batch.shape)
        completed = []
        for worker in range(batch.shape[0]):
            row, row_ids = batch[worker], ids[worker]
            starts = torch.cat([torch.zeros(1, dtype=torch.long), (row_ids[1:] != row_ids[:-1]).nonzero()[:, 0] + 1])
            ends = torch.cat([starts[1:], torch.tensor([row_ids.numel()])])
            for start, end in zip(starts.tolist(), ends.tolist()):
                episode = int(row_ids[start])
                pieces = [*self._running.pop(episode, []), row[start:end]]
                if not bool(done[worker, end - 1]):
                    self._running[episode] = pieces
                    continue
                steps = torch.cat(pieces) if len(pieces) > 1 else pieces[0].clone()
                steps.set(LAYOUT_KEY, torch.full(steps.shape, episode // self.group_size, dtype=torch.long))
                group = self.advantage.inv(steps)
                if group is not None:
                    completed.append(group)
        return torch.cat(completed) if completed else None
