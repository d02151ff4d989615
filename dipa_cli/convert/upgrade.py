"""``upgrade``: rewrite a dataset of an older dipa format as the current one, in place.

Format 1 kept the whole state in ``observation.state``; format 2 keeps there only the robot's
own state and puts the scene's (the task's ``environment_state_names``) in
``observation.environment_state``, as LeRobot's policies expect. The upgrade splits the state
column of every data file, the state statistics of ``meta/stats.json`` and of every episodes
file, and the feature of ``meta/info.json``; it writes the task options added since into the
task configuration (``Task.options_added_later``: the value those datasets were recorded
with). Every file is staged first and lands in one commit with the resealed manifest, so a
failed or interrupted upgrade leaves the format 1 dataset as it was.

Checkpoints and evaluations under ``dipa/`` are not touched: the state vector the policies
see keeps its names and order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from dipa_cli.dataset import layout, paths, rules, sidecar, stats
from dipa_cli.dataset.io_utils import column_to_numpy, read_parquet, write_data_file, write_episodes_file
from dipa_cli.dataset.layout import dipa_features, state_split
from dipa_cli.dataset.metadata import check_is_dipa_dataset, info_problems
from dipa_cli.dataset.storage import Transaction, WriterLock, dumps_json, roll_forward
from dipa_cli.dataset.validate import check_valid
from dipa_cli.dataset.verify import verify
from dipa_cli.errors import DatasetError

_STATE_STATS = f"stats/{layout.STATE}/"
_ENVIRONMENT_STATS = f"stats/{layout.ENVIRONMENT_STATE}/"


@dataclass
class UpgradeReport:
    from_version: int
    """The format the dataset had (the current one when there was nothing to do)."""
    environment_state_names: list[str]
    filled_options: dict
    """Task options written into the configuration, with their values."""
    files: int
    """Files rewritten."""


def upgrade(root: str | Path) -> UpgradeReport:
    """Upgrade the dataset at ``root`` to ``sidecar.FORMAT_VERSION``; afterwards it validates
    and matches its manifest. A dataset already current is left alone."""
    root = Path(root)
    check_is_dipa_dataset(root)
    lock = WriterLock(root)
    lock.acquire()
    try:
        roll_forward(root)
        meta = paths.read_json(root / layout.SIDECAR)
        version = meta.get("format_version") if isinstance(meta, dict) else None
        if version == sidecar.FORMAT_VERSION:
            return UpgradeReport(version, meta.get("environment_state_names", []), {}, 0)
        if version != 1:
            sidecar.check_format_version(root, meta)  # a newer format: says so
            raise DatasetError(f"{root / layout.SIDECAR}: format_version is {version!r}; dipa upgrades format 1")
        if (root / layout.MANIFEST).exists():
            problems = verify(root).problems
            if problems:
                raise DatasetError(f"{root} does not match its manifest ({problems[0]}); restore the copy "
                                   f"before upgrading it (`dipa dataset verify --dataset {root}`)")
        report = _upgrade_format_1(root, meta)
    finally:
        lock.release()
    check_valid(root)
    return report


def datasets_in(folder: str | Path) -> list[Path]:
    """The datasets directly below ``folder`` (an experiment's runs), in name order; a link
    among them is refused, as inside a dataset."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder} is not a folder")
    found = []
    for child in sorted(folder.iterdir()):
        if (child / layout.INFO).exists() or (child.is_symlink() and child.is_dir()):
            paths.check_no_links(folder, child.name, "an experiment folder")
            found.append(child)
    if not found:
        raise DatasetError(f"{folder} holds no dataset (no folder below it has meta/info.json)")
    return found


def _upgraded_sidecar(root: Path, meta: dict) -> tuple[dict, dict]:
    """The format 2 sidecar of a format 1 one, and the task options it fills in."""
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import available_tasks, task_class, task_from_config

    for key in ("task", "state_names"):
        if key not in meta:
            raise DatasetError(f"{root / layout.SIDECAR} has no {key}; it is not a dipa dataset's metadata")
    task, environment, filled = meta["task"], [], {}
    if isinstance(task, dict) and task.get("name") in available_tasks() and isinstance(task.get("config"), dict):
        filled = task_class(task["name"]).implied_options(task["config"])
        task = {**task, "config": {**task["config"], **filled}}
        try:
            declared = task_from_config(task["name"], task["config"])
        except TaskConfigError as err:
            raise DatasetError(f"{root}: its task configuration is not one the task accepts ({err}); "
                               f"nothing was changed") from None
        if list(declared.state_names) != meta["state_names"]:
            raise DatasetError(f"{root}: its state names are not those task {task['name']} declares with its "
                               f"configuration; nothing was changed")
        environment = list(declared.environment_state_names)
    upgraded = {**meta, "format_version": sidecar.FORMAT_VERSION, "task": task,
                "environment_state_names": environment}
    sidecar.validate_sidecar(upgraded)
    return upgraded, filled


def _upgrade_format_1(root: Path, meta: dict) -> UpgradeReport:
    upgraded, filled = _upgraded_sidecar(root, meta)
    info = paths.read_json(root / layout.INFO)
    problems = info_problems(info, {**meta, "environment_state_names": []})
    if problems:
        raise DatasetError(f"{root / layout.INFO}: {problems[0]}; nothing was changed")
    state_names = upgraded["state_names"]
    robot, environment = state_split(state_names, upgraded["environment_state_names"])
    features = dipa_features(state_names, upgraded["action_names"], upgraded["environment_state_names"])
    new_info = dict(info, features=_split_features(info["features"], features))

    tx = Transaction(root)
    files = 0
    try:
        if len(environment):
            for path in layout.parquet_files(root, layout.DATA_DIR):
                where = path.relative_to(root)
                table = read_parquet(path)
                feature = {layout.STATE: {"dtype": "float32", "shape": [len(state_names)], "names": state_names}}
                problems = rules.column_problems(table, feature, str(where))
                state = None if problems else column_to_numpy(table.column(layout.STATE), len(state_names))
                problems = problems or rules.finite_problems({layout.STATE: state}, str(where))
                if problems:
                    raise DatasetError(f"{problems[0]}; nothing was changed — run `dipa dataset validate`")
                write_data_file(_split_data(table, state, robot, environment), tx.stage_path(where))
                files += 1
            for path in layout.parquet_files(root, layout.EPISODES_DIR):
                table = _split_episode_stats(read_parquet(path), robot, environment)
                write_episodes_file(table, tx.stage_path(path.relative_to(root)))
                files += 1
            if (root / layout.STATS).exists():
                split = _split_stats(paths.read_json(root / layout.STATS), robot, environment)
                tx.stage_bytes(layout.STATS, dumps_json(split, indent=None))
                files += 1
        tx.stage_bytes(layout.SIDECAR, dumps_json(upgraded, indent=None))
        tx.stage_bytes(layout.INFO, dumps_json(new_info))  # info.json last: it marks a dataset
    except BaseException:
        tx.abort()
        raise
    tx.commit()
    return UpgradeReport(1, upgraded["environment_state_names"], filled, files + 2)


def _split_features(old: dict, new: dict) -> dict:
    """``old`` (info.json's features) with the state feature replaced by ``new``'s robot and
    environment state features, in its place."""
    out = {}
    for key, feature in old.items():
        if key == layout.STATE:
            out[layout.STATE] = new[layout.STATE]
            if layout.ENVIRONMENT_STATE in new:
                out[layout.ENVIRONMENT_STATE] = new[layout.ENVIRONMENT_STATE]
        else:
            out[key] = feature
    return out


def _vectors(values: np.ndarray, dtype) -> pa.Array:
    values = np.ascontiguousarray(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), dtype), values.shape[1])


def _split_data(table: pa.Table, state: np.ndarray, robot: np.ndarray, environment: np.ndarray) -> pa.Table:
    at = table.schema.get_field_index(layout.STATE)
    table = table.set_column(at, layout.STATE, _vectors(state[:, robot], pa.float32()))
    return table.add_column(at + 1, layout.ENVIRONMENT_STATE, _vectors(state[:, environment], pa.float32()))


def _split_episode_stats(table: pa.Table, robot: np.ndarray, environment: np.ndarray) -> pa.Table:
    """The per-episode state statistics columns (``stats/observation.state/<stat>``, lists of
    one value per dimension, or the count) split into robot and environment columns."""
    width = len(robot) + len(environment)
    for name in [n for n in table.column_names if n.startswith(_STATE_STATS)]:
        stat = name[len(_STATE_STATS):]
        column = table.column(name)
        at = table.schema.get_field_index(name)
        if stat == "count":
            table = table.add_column(at + 1, _ENVIRONMENT_STATS + stat, column)
            continue
        rows = column.to_pylist()
        if not all(isinstance(r, list) and len(r) == width for r in rows):
            raise DatasetError(f"meta/episodes: {name} does not hold {width} values per episode; "
                               f"run `dipa dataset validate`")
        values = np.asarray(rows, np.float64).reshape(len(rows), width)
        typ = column.type
        table = table.set_column(at, name, pa.array(values[:, robot].tolist(), typ))
        table = table.add_column(at + 1, _ENVIRONMENT_STATS + stat, pa.array(values[:, environment].tolist(), typ))
    return table


def _split_stats(raw, robot: np.ndarray, environment: np.ndarray) -> dict:
    try:
        parsed = stats.from_json(raw)
    except ValueError as err:
        raise DatasetError(f"{layout.STATS} is not LeRobot feature statistics ({err}); nothing was changed") from None
    state = parsed.get(layout.STATE)
    if state is None:
        raise DatasetError(f"{layout.STATS} has no statistics of {layout.STATE}; nothing was changed")
    width = len(robot) + len(environment)
    if any(len(v) != width for name, v in state.items() if name != "count"):
        raise DatasetError(f"{layout.STATS}: {layout.STATE} statistics are not {width} wide; nothing was changed")
    part = lambda index: {name: v if name == "count" else v[index] for name, v in state.items()}  # noqa: E731
    out = {}
    for key, value in parsed.items():
        if key == layout.STATE:
            out[layout.STATE], out[layout.ENVIRONMENT_STATE] = part(robot), part(environment)
        else:
            out[key] = value
    return stats.to_json(out)
