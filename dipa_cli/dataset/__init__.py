"""The dipa dataset: LeRobot v3.0 plus DIPA's per-step fields and metadata."""

from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset, check_is_dipa_dataset
from dipa_cli.dataset.episode import Episode

__all__ = ["DatasetSpec", "DipaDataset", "Episode", "check_is_dipa_dataset"]
