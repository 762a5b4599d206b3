"""What the benchmark scripts share: a timer and the CPU's name (printed beside every absolute figure)."""

from __future__ import annotations

import subprocess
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


def cpu_model() -> str:
    """``lscpu``'s model name (``"unknown CPU"`` where there is no ``lscpu``)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown CPU"
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name")),
                "unknown CPU")
