"""Trajectory datasets: resumable expert collection, imports (LeRobot, any TorchRL storage), the format, buffers."""

from rpt_torchrl.data.collect import CollectConfig, collect, collection_env
from rpt_torchrl.data.convert import from_tensordict
from rpt_torchrl.data.dataset import TrajectoryDataset, load_dataset
from rpt_torchrl.data.episodes import EpisodeSeeder
from rpt_torchrl.data.format import FORMAT_VERSION, DatasetError, read_meta

__all__ = [
    "CollectConfig",
    "collect",
    "collection_env",
    "from_tensordict",
    "TrajectoryDataset",
    "load_dataset",
    "EpisodeSeeder",
    "FORMAT_VERSION",
    "DatasetError",
    "read_meta",
]
