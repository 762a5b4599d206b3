"""LeRobot datasets in and out: ``import_lerobot`` (v2.1 and v3.0, local), ``export_lerobot`` (v3.0), recipes.

Needs the ``lerobot`` extra (``pip install -e ".[lerobot]"``: pyarrow for parquet, PyAV for mp4);
without it every reader and writer here raises a one-line
:class:`~rpt_torchrl.errors.MissingExtraError` naming that command. Nothing is downloaded:
the dataset must be on disk (see :mod:`rpt_torchrl.data.lerobot.recipes` for ``berkeley_rpt``).
"""

from rpt_torchrl.data.lerobot.export import export_lerobot
from rpt_torchrl.data.lerobot.importer import LeRobotImportConfig, camera_name, import_lerobot
from rpt_torchrl.data.lerobot.recipes import RECIPES, Recipe
from rpt_torchrl.data.lerobot.source import LeRobotSource
from rpt_torchrl.data.lerobot.video import decode_frames, encode_video

__all__ = ["LeRobotImportConfig", "LeRobotSource", "RECIPES", "Recipe", "camera_name", "decode_frames",
           "encode_video", "export_lerobot", "import_lerobot"]
