"""What the benchmark scripts share: a timer. (The CPU's name beside every absolute figure is
:func:`rpt_torchrl.machine.cpu_description`, the one the results files record.)"""

from __future__ import annotations

import time
from collections.abc import Callable


def timed(fn: Callable[[], object], repeats: int) -> float:
    """Mean milliseconds of ``fn()`` over ``repeats`` calls, after 3 warm-up calls."""
    for _ in range(3):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1e3
