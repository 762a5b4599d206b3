"""rpt_torchrl: RPT (Radosavovic et al., CoRL 2023) sensorimotor pre-training as TorchRL pieces.

Subpackages, one concern each: ``envs`` (the simulated Franka and its four tasks),
``expert`` (scripted demonstrations), and, as they land, ``data``, ``vision``, ``models``,
``objectives``, ``train``.

Importing the package itself is cheap (no torch; ``keys`` loads on first use), so the
``rpt-torchrl`` command line starts at once. PyTorch must still be loaded before MuJoCo's GL
(Mesa) is: every path to MuJoCo goes through ``rpt_torchrl.envs``, which imports torch first
(see ``rpt_torchrl._rendering``).
"""

import importlib
from typing import Any

__version__ = "0.1.0"

__all__ = ["keys", "__version__"]


def __getattr__(name: str) -> Any:
    # ``rpt_torchrl.keys`` imports TorchRL's key schema (and so torch): load it when first used.
    if name == "keys":
        return importlib.import_module("rpt_torchrl.keys")
    raise AttributeError(f"module 'rpt_torchrl' has no attribute {name!r}")
