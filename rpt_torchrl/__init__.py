"""rpt_torchrl: RPT (Radosavovic et al., CoRL 2023) sensorimotor pre-training as TorchRL pieces.

Subpackages, one concern each: ``envs`` (the simulated Franka and its four tasks),
``expert`` (scripted demonstrations), and, as they land, ``data``, ``vision``, ``models``,
``objectives``, ``train``.
"""

import torch  # noqa: F401  -- import before anything that may load Mesa (see _rendering).

from rpt_torchrl import keys

__version__ = "0.1.0"

__all__ = ["keys", "__version__"]
