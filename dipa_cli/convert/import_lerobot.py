"""Bring a plain LeRobot v3.0 dataset (no ``iteration``, no ``meta/dipa.json``) into dipa's format.

Without mode labels the only honest labelling is one manual mode covering every step:
the result is the no-partial-automation setting (what DART and BC learn from). A dataset with
a ``mode`` column keeps it, mapped through a mode table the caller gives (``ModeLabel``s: the
column value, the mode's name, whether it is manual), in the order of the table: the k-th
label becomes mode k and the cycle is the table's order. Either way every episode is iteration
1 with zero disturbance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from dipa_cli import limits
from dipa_cli.dataset import layout, paths
from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.io_utils import column_to_numpy, read_parquet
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
    paths.check_no_links(source, layout.INFO, "the source")
    if not info_path.exists():
        raise DatasetError(f"{source} is not a LeRobot dataset (no meta/info.json)")
    paths.check_no_links_under(source)  # nothing is read from outside the source
    info = paths.read_json(info_path)
    if not isinstance(info, dict):
        raise DatasetError(f"{info_path} is not a JSON object")
    if info.get("codebase_version") != layout.CODEBASE_VERSION:
        raise DatasetError(f"{source} is a LeRobot {info.get('codebase_version')} dataset; import reads v3.0")
    if not isinstance(info.get("features"), dict):
        raise DatasetError(f"{info_path}: features must be an object")
    return info


@dataclass(frozen=True)
class ModeLabel:
    """One row of the mode table an imported ``mode`` column is read with."""

    value: int
    """The value the mode column holds for this mode."""
    name: str
    manual: bool


def _mode_feature(source: Path, features: dict, mode_table: Sequence[ModeLabel] | None) -> bool:
    """Whether ``mode`` is read from the data: refuses a mode column without a table and a
    table without a mode column."""
    feature = features.get(layout.MODE)
    if feature is None:
        if mode_table:
            raise DatasetError(f"{source} has no {layout.MODE} feature; a mode table (--mode) maps the values "
                               f"of one (leave it out to label every step with one manual mode)")
        return False
    if not (isinstance(feature, dict) and feature.get("dtype") in ("int64", "int32", "int16", "int8")
            and feature.get("shape") == [1]):
        raise DatasetError(f"{source}: feature {layout.MODE} is not one whole number per step "
                           f"({feature.get('dtype') if isinstance(feature, dict) else feature!r})")
    if not mode_table:
        raise DatasetError(f"{source} has a {layout.MODE} column; give its mode table, one --mode "
                           f"VALUE=NAME:manual|auto per value it holds")
    values = [label.value for label in mode_table]
    if len(set(values)) != len(values):
        raise DatasetError("the mode table (--mode) names a mode column value twice")
    return True


def _modes_of(column: pa.ChunkedArray, mode_ids: dict[int, int], path: Path) -> np.ndarray:
    """The mode ids of a ``mode`` column (scalars or one-element lists, as LeRobot writes
    shape [1]), through ``mode_ids`` (column value → id)."""
    typ = column.type
    width = 1 if pa.types.is_list(typ) or pa.types.is_fixed_size_list(typ) else None
    value_type = typ.value_type if width else typ
    if not pa.types.is_integer(value_type) or column.null_count:
        raise DatasetError(f"{path}: column {layout.MODE} is {typ}, expected whole numbers")
    try:
        values = column_to_numpy(column, width).reshape(-1)
    except (ValueError, pa.ArrowException):
        raise DatasetError(f"{path}: column {layout.MODE} does not hold one value per step") from None
    unknown = sorted(set(np.unique(values).tolist()) - set(mode_ids))
    if unknown:
        raise DatasetError(f"{path}: the {layout.MODE} column holds {unknown[:10]}, which the mode table "
                           f"does not map; it maps {sorted(mode_ids)}")
    keys = np.array(sorted(mode_ids), np.int64)
    ids = np.array([mode_ids[k] for k in keys], np.int64)
    return ids[np.searchsorted(keys, values)]


@dataclass
class LeRobotSource:
    """A plain LeRobot v3.0 dataset read for import: its layout and every episode's arrays."""

    root: Path
    fps: int | None
    state_names: list[str]
    """The robot's state names, then the environment state's (``observation.environment_state``)."""
    action_names: list[str]
    episodes: list[tuple[np.ndarray, np.ndarray]]
    """(state (T, S), action (T, A)) per episode, in order."""
    environment_state_names: list[str] = field(default_factory=list)
    modes: list[np.ndarray] | None = None
    """Per episode, the mode ids its ``mode`` column holds through the mode table; None without one."""


def read_lerobot(source: str | Path, out: str | Path, mode_table: Sequence[ModeLabel] | None = None, *,
                 relabel: bool = False) -> LeRobotSource:
    """Read the LeRobot dataset ``source`` for import into the new dataset ``out`` (refused
    when ``out`` is inside it or exists); its ``mode`` column through ``mode_table`` when it has
    one, or not at all with ``relabel`` (the caller labels the modes)."""
    source, out = Path(source), Path(out)
    info = _read_info(source)
    if out.resolve().is_relative_to(source.resolve()):
        raise DatasetError(f"{out} is inside {source}; import writes a new dataset beside its source")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} already exists; import writes a new dataset")
    features = info["features"]
    state_dim, state_names = _vector_feature(source, features, layout.STATE)
    action_dim, action_names = _vector_feature(source, features, layout.ACTION)
    with_modes = not relabel and _mode_feature(source, features, mode_table)
    environment_dim, environment_names = 0, []
    if layout.ENVIRONMENT_STATE in features:
        environment_dim, environment_names = _vector_feature(source, features, layout.ENVIRONMENT_STATE)
        environment_names = environment_names or [f"environment_state_{i}" for i in range(environment_dim)]
    mode_ids = {label.value: i for i, label in enumerate(mode_table)} if with_modes else {}
    columns = [layout.STATE, layout.ACTION, "episode_index"] + ([layout.MODE] if with_modes else [])
    columns += [layout.ENVIRONMENT_STATE] if environment_dim else []
    episodes, modes = [], []
    for path in layout.parquet_files(source, layout.DATA_DIR):
        table = read_parquet(path, columns=columns)
        try:
            ep_index = column_to_numpy(table.column("episode_index"), None)
            state = column_to_numpy(table.column(layout.STATE), state_dim)
            if environment_dim:
                state = np.concatenate([state, column_to_numpy(table.column(layout.ENVIRONMENT_STATE),
                                                               environment_dim)], axis=1)
            action = column_to_numpy(table.column(layout.ACTION), action_dim)
        except (ValueError, TypeError, pa.ArrowException):
            raise DatasetError(f"{path}: the columns do not hold {state_dim}-wide states and {action_dim}-wide "
                               f"actions, as meta/info.json says") from None
        mode = _modes_of(table.column(layout.MODE), mode_ids, path) if with_modes else None
        bounds = np.flatnonzero(np.diff(ep_index)) + 1
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ep_index)]):
            episodes.append((state[lo:hi], action[lo:hi]))
            if with_modes:
                modes.append(mode[lo:hi])
    if not episodes:
        raise DatasetError(f"{source} holds no frames")
    return LeRobotSource(root=source, fps=info.get("fps"),
                         state_names=(state_names or [f"state_{i}" for i in range(state_dim)]) + environment_names,
                         action_names=action_names or [f"action_{i}" for i in range(action_dim)], episodes=episodes,
                         environment_state_names=environment_names, modes=modes if with_modes else None)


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
                   task_name: str | None = None, mode_table: Sequence[ModeLabel] | None = None) -> DipaDataset:
    """A new dipa dataset at ``out`` with the episodes of the LeRobot dataset ``source``; its
    ``mode`` column, if it has one, read through ``mode_table`` (see the module docstring),
    otherwise one manual mode named ``mode_name``."""
    read = read_lerobot(source, out, mode_table)
    if read.modes is not None:
        modes = [{"id": i, "name": label.name, "manual": label.manual} for i, label in enumerate(mode_table)]
        labelling = {"mode column": {str(label.value): i for i, label in enumerate(mode_table)}}
    else:
        modes, labelling = [{"id": 0, "name": mode_name, "manual": True}], "single manual mode"
    spec = DatasetSpec(task_name="imported" if task_name is None else task_name,
                       task_config={"source": str(read.root.resolve()), "labelling": labelling},
                       modes=modes, cycle=[m["id"] for m in modes], state_names=read.state_names,
                       action_names=read.action_names, fps=read.fps,
                       environment_state_names=read.environment_state_names)
    return write_imported(read, out, spec, read.modes if read.modes is not None
                          else [np.zeros(len(state), np.int64) for state, _ in read.episodes])

