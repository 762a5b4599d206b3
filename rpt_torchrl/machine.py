"""The machine a result was measured on, in one line: what every report, table and results file records.

Two facts in it change results, not only timings: the CPU's vector extensions (an MAE trained on
AVX-512 and one trained on AVX2 are different draws, since their float sums round differently)
and the simulator's release (MuJoCo 4.2.0 broke the gripper). A table that pools points from
several sessions names each point's machine from its own ``results.json``.
"""

from __future__ import annotations

import importlib.metadata
import os
import pathlib
import platform

VECTOR_EXTENSIONS = (("amx_tile", "AMX"), ("avx512f", "AVX-512"), ("avx2", "AVX2"))
"""``/proc/cpuinfo`` flags named in :func:`cpu_description`, widest first."""


def cpu_description(cpuinfo: str | None = None) -> str:
    """The CPU's model name and its vector extensions, e.g. ``"AMD EPYC (AVX2)"``.

    Args:
        cpuinfo: the text of ``/proc/cpuinfo``. Defaults to ``None``: read from this machine
            (``platform.processor()`` where there is no such file).

    Examples:
        >>> cpu_description("model name\\t: AMD EPYC\\nflags\\t\\t: fpu sse2 avx avx2 fma\\n")
        'AMD EPYC (AVX2)'
        >>> cpu_description("model name : Intel(R) Xeon(R) Platinum\\nflags : avx2 avx512f amx_tile\\n")
        'Intel(R) Xeon(R) Platinum (AVX-512, AMX)'
    """
    if cpuinfo is None:
        path = pathlib.Path("/proc/cpuinfo")
        if not path.exists():
            return platform.processor() or "unknown CPU"
        cpuinfo = path.read_text(errors="replace")
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())  # the first processor's entry
    name = fields.get("model name") or platform.processor() or "unknown CPU"
    flags = set(fields.get("flags", "").split())
    present = [label for flag, label in VECTOR_EXTENSIONS if flag in flags]
    # AMX comes with AVX-512, which implies AVX2: name the widest, and AVX-512 beside AMX.
    extensions = ("AVX-512, AMX" if "AMX" in present else present[0]) if present else "no AVX2"
    return f"{name} ({extensions})"


def _version(distribution: str) -> str:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def accelerator_description() -> str:
    """The first CUDA device's name, or ``"no GPU"``.

    Recording the machine never fails a finished run: a CUDA that reports itself available but
    cannot name its device (a driver mismatch; a test's stand-in) reads ``"an unnamed CUDA device"``.
    """
    import torch

    if not torch.cuda.is_available():
        return "no GPU"
    try:
        return torch.cuda.get_device_name(0)
    except Exception:  # noqa: BLE001 -- whatever the driver raises, the record must still be written
        return "an unnamed CUDA device"


def machine_description() -> str:
    """One line naming the machine: OS, CPU and its vector extensions, cores, accelerator, versions.

    Examples:
        >>> line = machine_description()
        >>> "CPU cores" in line and "mujoco " in line and "dm-control " in line
        True
    """
    import torch

    return (f"{platform.system()} {platform.machine()}, {cpu_description()}, {os.cpu_count()} CPU cores, "
            f"{accelerator_description()}, Python {platform.python_version()}, torch {torch.__version__}, "
            f"mujoco {_version('mujoco')}, dm-control {_version('dm-control')}")
