"""Bring a plain LeRobot v3.0 dataset (no ``mode``/``iteration``) into dipa's format.

Without mode labels the only honest labelling is one manual mode covering every step:
the result is the no-partial-automation setting (what DART and BC learn from), iteration 1,
zero disturbance.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from dipa_cli import limits
from dipa_cli.dataset import layout, paths
from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset, column_to_numpy, read_parquet
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.storage import new_folder
from dipa_cli.dataset.validate import spec_problems
from dipa_cli.errors import DatasetError


def _vector_feature(source: Path, features: dict, key: str) -> tuple[int, list[str] | None]:
    """The width and the names of the vector feature ``key`` of a LeRobot info.json."""
    feature = features.get(key)
    shape = feature.get("shape") if isinstance(feature, dict) else None
    if not (isinstance(shape, list) and len(shape) == 1 and type(shape[0]) is int):
        raise DatasetError(f"{source} has no vector feature {key}; dipa needs a state and an action vector")
    width, names = shape[0], feature.get("names")
    if not 1 <= width <= limits.MAX_VECTOR_WIDTH:
        raise DatasetError(f"{source}: feature {key} has {width} dimensions; dipa takes 1 to {limits.MAX_VECTOR_WIDTH}")
    if names is not None and not (isinstance(names, list) and len(names) == width):
        raise DatasetError(f"{source}: feature {key} has {width} dimensions but names {names!r}")
    return width, names


def _read_info(source: Path) -> dict:
    info_path = source / layout.INFO
    if not info_path.exists():
        raise DatasetError(f"{source} is not a LeRobot dataset (no meta/info.json)")
    info = paths.read_json(info_path)
    if not isinstance(info, dict):
        raise DatasetError(f"{info_path} is not a JSON object")
    if info.get("codebase_version") != layout.CODEBASE_VERSION:
        raise DatasetError(f"{source} is a LeRobot {info.get('codebase_version')} dataset; import reads v3.0")
    if not isinstance(info.get("features"), dict):
        raise DatasetError(f"{info_path}: features must be an object")
    return info


@dataclass
class LeRobotSource:
    """A plain LeRobot v3.0 dataset read for import: its layout and every episode's arrays."""

    root: Path
    fps: int | None
    state_names: list[str]
    action_names: list[str]
    episodes: list[tuple[np.ndarray, np.ndarray]]
    """(state (T, S), action (T, A)) per episode, in order."""


def read_lerobot(source: str | Path, out: str | Path) -> LeRobotSource:
    """Read the LeRobot dataset ``source`` for import into the new dataset ``out`` (refused
    when ``out`` is inside it or exists)."""
    source, out = Path(source), Path(out)
    info = _read_info(source)
    if out.resolve().is_relative_to(source.resolve()):
        raise DatasetError(f"{out} is inside {source}; import writes a new dataset beside its source")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} already exists; import writes a new dataset")
    features = info["features"]
    state_dim, state_names = _vector_feature(source, features, layout.STATE)
    action_dim, action_names = _vector_feature(source, features, layout.ACTION)
    episodes = []
    for path in layout.parquet_files(source, layout.DATA_DIR):
        table = read_parquet(path, columns=[layout.STATE, layout.ACTION, "episode_index"])
        try:
            ep_index = column_to_numpy(table.column("episode_index"), None)
            state = column_to_numpy(table.column(layout.STATE), state_dim)
            action = column_to_numpy(table.column(layout.ACTION), action_dim)
        except (ValueError, TypeError, pa.ArrowException):
            raise DatasetError(f"{path}: the columns do not hold {state_dim}-wide states and {action_dim}-wide "
                               f"actions, as meta/info.json says") from None
        bounds = np.flatnonzero(np.diff(ep_index)) + 1
        episodes += [(state[lo:hi], action[lo:hi]) for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ep_index)])]
    if not episodes:
        raise DatasetError(f"{source} holds no frames")
    return LeRobotSource(root=source, fps=info.get("fps"),
                         state_names=state_names or [f"state_{i}" for i in range(state_dim)],
                         action_names=action_names or [f"action_{i}" for i in range(action_dim)], episodes=episodes)


def write_imported(source: LeRobotSource, out: str | Path, spec: DatasetSpec, modes: list[np.ndarray]) -> DipaDataset:
    """A new dipa dataset at ``out`` holding ``source``'s episodes with these per-step ``modes``
    (iteration 1, zero disturbance), written whole or not at all."""
    problems = spec_problems(spec)
    if problems:
        raise DatasetError(f"{source.root} cannot be imported: {problems[0]}")
    episodes = [Episode(state=state, action=action, disturbance=np.zeros_like(action), mode=mode, iteration=1,
                        operator_kind="imported", operator_id=f"lerobot:{source.root.name}", success=False)
                for (state, action), mode in zip(source.episodes, modes)]
    with new_folder(Path(out)) as staging:
        with DipaDataset.create(staging, spec) as ds:
            ds.append_episodes(episodes)
    return DipaDataset.open(out)


def import_lerobot(source: str | Path, out: str | Path, *, mode_name: str = "manual",
                   task_name: str | None = None) -> DipaDataset:
    read = read_lerobot(source, out)
    spec = DatasetSpec(task_name="imported" if task_name is None else task_name,
                       task_config={"source": str(read.root.resolve()), "labelling": "single manual mode"},
                       modes=[{"id": 0, "name": mode_name, "manual": True}], cycle=[0],
                       state_names=read.state_names, action_names=read.action_names, fps=read.fps)
    return write_imported(read, out, spec, [np.zeros(len(state), np.int64) for state, _ in read.episodes])
