"""Headless rendering backend: chosen once per process, before MuJoCo's GL is loaded.

MuJoCo reads ``MUJOCO_GL`` when its rendering module is first imported, so the choice has to
be made before that. EGL (through Mesa's llvmpipe on a CPU-only machine) is fastest; OSMesa is
the fallback. A user's own ``MUJOCO_GL`` always wins. The result is written back to
``os.environ`` so that worker processes (``ParallelEnv``, collectors) inherit it without
probing again.

Import order matters too: PyTorch must be imported before Mesa's LLVM is loaded, or the two
LLVM copies (Mesa's and triton's) clash and the process segfaults. This module imports torch
first for that reason.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import torch  # noqa: F401  -- must precede any Mesa/EGL load, see module docstring.

logger = logging.getLogger(__name__)

_BACKENDS = ("egl", "osmesa")
_PROBE = (
    "import os, sys\n"
    "os.environ['MUJOCO_GL'] = os.environ['PYOPENGL_PLATFORM'] = sys.argv[1]\n"
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 8, 8)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "assert r.render().shape == (8, 8, 3)\n"
)


def _backend_works(backend: str) -> bool:
    """Renders one tiny frame in a subprocess, so a failing backend cannot poison this one."""
    try:
        result = subprocess.run(
            [sys.executable, "-c", _PROBE, backend],
            capture_output=True,
            timeout=60,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0


def select_rendering_backend() -> str:
    """Returns the MuJoCo GL backend for this process, choosing and exporting it if unset.

    Returns:
        The value of ``MUJOCO_GL`` now in force (``"egl"`` or ``"osmesa"``, or whatever the
        user had set).

    Raises:
        RuntimeError: if neither EGL nor OSMesa can render, with the package to install.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    for backend in _BACKENDS:
        if _backend_works(backend):
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            logger.info("rpt_torchrl renders with MUJOCO_GL=%s", backend)
            return backend
    raise RuntimeError(
        "No headless MuJoCo rendering backend works on this machine: tried "
        f"{', '.join(_BACKENDS)}. Install Mesa's OSMesa (Debian/Ubuntu: "
        "`apt-get install -y libosmesa6`) or EGL (`libegl1`), or pass from_pixels=False."
    )
