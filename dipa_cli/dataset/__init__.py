"""The dipa dataset: LeRobot v3.0 plus DIPA's per-step fields and metadata.

Its names are imported on first use, so that a process needing one module of the package (the
video encoding process needs ``stats``) does not import the whole dataset (pyarrow with it)."""

__all__ = ["DatasetSpec", "DipaDataset", "Episode", "check_is_dipa_dataset"]


def __getattr__(name: str):
    if name == "Episode":
        from dipa_cli.dataset.episode import Episode

        return Episode
    if name in __all__:
        from dipa_cli.dataset import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
