"""Which steps' camera frames a chunk executor reads, so an env renders only those.

An open-loop executor (TorchRL's ``MultiStepActorWrapper`` with ``replan_interval`` ``k``) queries
the actor at steps ``0, k, 2k, …`` of an episode (step 0 is the reset's observation), and a
query reads the context window of the last ``T`` observations. The frames of the other steps
are never read: with RPT's ``T = 8`` and ``k = 16`` half of them, with the peers' ``T = 1``
fifteen of sixteen. A task built with a :class:`FrameSchedule` renders only the steps it names,
leaves zeros elsewhere, and says which in ``("observation", "rendered")``
(:data:`~rpt_torchrl.keys.RENDERED_KEY`), which ``LatentVisionTransform`` reads to encode only
those frames.
"""

from __future__ import annotations

import dataclasses

__all__ = ["FrameSchedule"]


@dataclasses.dataclass(frozen=True)
class FrameSchedule:
    """The observations an executor that queries every ``interval`` steps on ``context`` of them reads.

    Observation ``t`` (``0`` after a reset) is read iff a query at some ``q * interval`` has
    ``q * interval - context < t <= q * interval``.

    Args:
        interval: steps between queries (``MultiStepActorWrapper``'s ``replan_interval``).
        context: observations a query reads (the actor's context length ``T``).

    Examples:
        >>> schedule = FrameSchedule(interval=4, context=2)
        >>> [schedule.renders(t) for t in range(9)]
        [True, False, False, True, True, False, False, True, True]
        >>> FrameSchedule(interval=16, context=16).every_step
        True
    """

    interval: int
    context: int

    def __post_init__(self) -> None:
        for name in ("interval", "context"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FrameSchedule {name} must be a positive int (steps); got {value!r}.")

    @property
    def every_step(self) -> bool:
        """Whether every observation is read (``context >= interval``): nothing to skip."""
        return self.context >= self.interval

    def renders(self, step: int) -> bool:
        """Whether observation ``step`` of an episode is read."""
        phase = step % self.interval
        return phase == 0 or phase > self.interval - self.context
