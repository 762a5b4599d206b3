"""The LeRobot extra (``pip install -e ".[lerobot]"``): pyarrow for parquet, PyAV for mp4."""

from __future__ import annotations

import importlib
from types import ModuleType

from rpt_torchrl.errors import MissingExtraError

INSTALL = 'pip install -e ".[lerobot]" (in the rpt_torchrl checkout), or pip install pyarrow av'
"""The command the error names."""


def require(module: str) -> ModuleType:
    """Imports ``module`` (``pyarrow.parquet``, ``av``, ...); a missing one raises a one-line :class:`MissingExtraError`.

    Examples:
        >>> require("json").__name__
        'json'
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        root = module.split(".")[0]
        raise MissingExtraError(f"LeRobot datasets need {root}, which is not installed: {INSTALL}.") from err
