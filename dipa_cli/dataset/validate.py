"""``validate(root)``: every way a dipa dataset can be broken, as a list of problems.

Everything here reads files from elsewhere, so no check trusts a type: a number where a list
belongs, or a missing key, is one more problem, never an exception.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa

from dipa_cli import limits
from dipa_cli.dataset import layout, paths, rules, sidecar, video
from dipa_cli.dataset.io_utils import column_to_numpy, read_parquet
from dipa_cli.dataset.layout import dipa_features
from dipa_cli.dataset.metadata import DatasetSpec, info_problems, template_problems
from dipa_cli.dataset.storage import reading
from dipa_cli.errors import DatasetError

_STATISTICS = ("min", "max", "mean", "std", "count")
_EPISODE_COLUMNS = ("episode_index", "dataset_from_index", "dataset_to_index")


def _is_int(value) -> bool:
    return type(value) is int


def _finite_numbers(values, count: int) -> bool:
    return (isinstance(values, list) and len(values) == count
            and all(type(v) in (int, float) and math.isfinite(v) for v in values))


# The layout: task, modes, names, fps, method ------------------------------------------------

def _names_problems(what: str, names) -> list[str]:
    if not (isinstance(names, list) and 1 <= len(names) <= limits.MAX_VECTOR_WIDTH
            and all(isinstance(n, str) for n in names)):
        return [f"the {what} names must be a list of 1 to {limits.MAX_VECTOR_WIDTH} strings"]
    if len(set(names)) != len(names):
        return [f"two {what} dimensions have the same name"]
    return []


def spec_problems(spec: DatasetSpec) -> list[str]:
    """What is wrong with a dataset layout, whether read from a dataset, a recording's metadata
    or another dataset: types, the mode table, bounds, the method, and, for an installed task,
    whether the task with this configuration has exactly this layout."""
    from dipa_cli.methods import METHODS

    problems = []
    if not (isinstance(spec.task_name, str) and spec.task_name):
        problems.append("the task name must be a non-empty string")
    else:
        problems += rules.provenance_problems(task_name=spec.task_name)
    if not isinstance(spec.task_config, dict):
        problems.append("the task configuration must be an object")
    if not (_is_int(spec.fps) and 1 <= spec.fps <= limits.MAX_FPS):
        problems.append(f"fps must be an integer from 1 to {limits.MAX_FPS}, got {spec.fps!r}")
    if spec.method is not None and (not isinstance(spec.method, str) or spec.method not in METHODS):
        problems.append(f"unknown method {spec.method!r}; dipa knows {', '.join(METHODS)}")
    problems += _names_problems("state", spec.state_names) + _names_problems("action", spec.action_names)
    problems += robot_type_problems(spec.robot_type)
    if not problems:
        problems += rules.environment_names_problems(spec.state_names, spec.environment_state_names)
    problems += rules.mode_table_problems(spec.modes, spec.cycle)
    return problems or _task_problems(spec)


def robot_type_problems(robot_type) -> list[str]:
    """LeRobot's ``robot_type``: null or a name of 1 to 128 printable characters."""
    if robot_type is None or (isinstance(robot_type, str) and 0 < len(robot_type) <= 128 and robot_type.isprintable()):
        return []
    return [f"robot_type must be null or a name of 1 to 128 printable characters, got {str(robot_type)[:80]!r}"]


def _task_problems(spec: DatasetSpec) -> list[str]:
    """An installed task must accept the configuration and declare the same layout."""
    from dipa_cli.methods import METHODS
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import available_tasks, task_from_config

    if spec.task_name not in available_tasks():
        return []  # recorded elsewhere (an import, a task not installed here): nothing to compare
    try:
        task = task_from_config(spec.task_name, spec.task_config)
    except TaskConfigError as err:
        return [f"the task configuration is not one the task accepts: {err}"]
    declared = DatasetSpec.from_task(task, method=spec.method)
    problems = [f"the {what} differs from what task {spec.task_name} declares with this configuration"
                for what, field in (("mode table", "modes"), ("mode cycle", "cycle"), ("state names", "state_names"),
                                    ("environment state names", "environment_state_names"),
                                    ("action names", "action_names"), ("fps", "fps"))
                if getattr(declared, field) != getattr(spec, field)]
    method = METHODS.get(spec.method)
    if method is not None and method.partial_automation != task.partial_automation:
        problems.append(f"method {method.name} {'needs' if method.partial_automation else 'excludes'} partial "
                        f"automation, the task configuration {'has' if task.partial_automation else 'has none'}")
    return problems


def sigma_problems(history: list[dict], action_dim: int) -> list[str]:
    """Each Σ_k must be A non-negative variances, or an A × A symmetric covariance."""
    problems = []
    for entry in history:
        k, full = entry["iteration"], entry["full_covariance"]
        want = (action_dim, action_dim) if full else (action_dim,)
        try:
            sigma = np.asarray(entry["sigma"], np.float64)
        except (ValueError, TypeError):
            problems.append(f"meta/dipa.json: Σ_{k} is not a vector or a matrix of numbers")
            continue
        if sigma.shape != want:
            problems.append(f"meta/dipa.json: Σ_{k} has shape {sigma.shape}, expected {want} "
                            f"({'a full covariance' if full else 'one variance per action dimension'})")
        elif not np.all(np.isfinite(sigma)):
            problems.append(f"meta/dipa.json: Σ_{k} has NaN or infinite entries")
        elif np.any((np.diag(sigma) if full else sigma) < 0):
            problems.append(f"meta/dipa.json: Σ_{k} has a negative variance")
        elif full and not np.allclose(sigma, sigma.T):
            problems.append(f"meta/dipa.json: Σ_{k} is not symmetric")
    return problems


# info.json, stats.json, tasks.parquet ---------------------------------------------------------

def _info_problems(root: Path) -> list[str]:
    """Wrong types in info.json, found before anything else reads it. A file that is not a v3.0
    info.json at all is left to ``DipaDataset.open``, which says what the folder is."""
    try:
        info = paths.read_json(root / layout.INFO)
    except DatasetError:
        return []
    if not isinstance(info, dict) or info.get("codebase_version") != layout.CODEBASE_VERSION:
        return []
    problems = []
    features = info.get("features")
    if not (isinstance(features, dict) and all(isinstance(f, dict) for f in features.values())):
        problems.append("meta/info.json: features must be an object of feature objects")
    fps = info.get("fps")
    if not (_is_int(fps) and 1 <= fps <= limits.MAX_FPS):
        problems.append(f"meta/info.json: fps must be an integer from 1 to {limits.MAX_FPS}, got {fps!r}")
    for key in ("total_episodes", "total_frames"):
        if not (_is_int(info.get(key)) and info[key] >= 0):
            problems.append(f"meta/info.json: {key} must be a non-negative integer, got {info.get(key)!r}")
    problems += [f"meta/info.json: {p}" for p in robot_type_problems(info.get("robot_type"))]
    return problems + [f"meta/info.json: {p}" for p in template_problems(info)]


def _feature_problems(features: dict, expected: dict) -> list[str]:
    problems = []
    for key, want in expected.items():
        have = features.get(key)
        if have is None:
            problems.append(f"meta/info.json: feature {key} is missing")
        elif have.get("dtype") != want["dtype"] or have.get("shape") != want["shape"]:
            problems.append(f"meta/info.json: feature {key} is {have.get('dtype')} {have.get('shape')}, "
                            f"expected {want['dtype']} {want['shape']}")
        elif want["names"] is not None and have.get("names") != want["names"]:
            problems.append(f"meta/info.json: feature {key} names differ from meta/dipa.json")
    return problems


def _stats_problems(root: Path, expected: dict) -> list[str]:
    path = root / layout.STATS
    if not path.exists():
        return [f"{layout.STATS} is missing"]
    try:
        raw = paths.read_json(path)
    except DatasetError as err:
        return [str(err)]
    if not isinstance(raw, dict):
        return [f"{layout.STATS} is not a JSON object"]
    problems = []
    for key, feature in expected.items():
        entry = raw.get(key)
        if not isinstance(entry, dict):
            problems.append(f"{layout.STATS} has no statistics of {key}")
            continue
        for name in _STATISTICS:
            width = 1 if name == "count" else feature["shape"][0]
            if not _finite_numbers(entry.get(name), width):
                problems.append(f"{layout.STATS}: {key}/{name} is not a list of {width} finite numbers")
    return problems


def _task_indices(root: Path, problems: list[str]) -> set[int]:
    """The task indices of ``meta/tasks.parquet`` (empty, with a problem, when it is unusable)."""
    table = _read_parquet(root / layout.TASKS, problems)
    if table is None:
        return set()
    schema = table.schema
    if "task" not in schema.names or "task_index" not in schema.names:
        problems.append(f"{layout.TASKS} must have the columns task and task_index")
    elif not (pa.types.is_string(schema.field("task").type) or pa.types.is_large_string(schema.field("task").type)):
        problems.append(f"{layout.TASKS}: column task is {schema.field('task').type}, expected strings")
    elif not pa.types.is_integer(schema.field("task_index").type):
        problems.append(f"{layout.TASKS}: column task_index is {schema.field('task_index').type}, expected integers")
    elif table.num_rows == 0:
        problems.append(f"{layout.TASKS} holds no task")
    elif sorted(table.column("task_index").to_pylist()) != list(range(table.num_rows)):
        problems.append(f"{layout.TASKS}: task indices are not 0..{table.num_rows - 1}")
    else:
        return set(range(table.num_rows))
    return set()


# Frames ---------------------------------------------------------------------------------------

def _read_parquet(path: Path, problems: list[str]) -> pa.Table | None:
    try:
        return read_parquet(path)
    except DatasetError as err:
        problems.append(str(err))
        return None


def _episode_rows(root: Path, problems: list[str]) -> list[dict] | None:
    """The rows of ``meta/episodes`` (without statistics), or None when a file is unusable."""
    rows = []
    for path in layout.parquet_files(root, layout.EPISODES_DIR):
        table = _read_parquet(path, problems)
        if table is None:
            return None
        where = path.relative_to(root)
        missing = [c for c in _EPISODE_COLUMNS if c not in table.column_names]
        if missing:
            problems.append(f"{where}: columns {missing} are missing")
            return None
        wrong = [c for c in _EPISODE_COLUMNS if not pa.types.is_integer(table.schema.field(c).type)
                 or table.column(c).null_count]
        if wrong:
            problems.append(f"{where}: columns {wrong} must hold integers")
            return None
        rows += table.select(list(_EPISODE_COLUMNS)).to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    return rows


# The whole dataset ----------------------------------------------------------------------------

def validate(root: str | Path, *, frames: bool = True, meta: dict | None = None) -> list[str]:
    """All problems found in the dataset at ``root`` (empty when it is valid); with
    ``frames=False`` only its metadata is checked, not the data files (before an append);
    with ``meta``, the folder is checked as if ``meta`` were its ``meta/dipa.json`` (a sidecar
    about to be written).

    Raises ``DatasetError`` only when ``root`` is not a dipa dataset at all.
    """
    root = Path(root)
    with reading(root):  # one commit's files, never a commit half-landed
        return _problems(root, frames, meta)


def _problems(root: Path, frames: bool, meta: dict | None) -> list[str]:
    from dipa_cli.dataset.dataset import DipaDataset

    problems = _info_problems(root)
    if problems:
        return problems
    if meta is None:
        ds = DipaDataset.open(root)  # recovers an interrupted commit; checks what the folder is
    else:
        info = paths.read_json(root / layout.INFO)
        if not (isinstance(info, dict) and isinstance(info.get("features"), dict)):
            raise DatasetError(f"{root} is not a LeRobot {layout.CODEBASE_VERSION} dataset")
        problems = [f"meta/dipa.json: {e}" for e in sidecar.schema_errors(meta)]
        problems = problems or [f"meta/info.json: {p}" for p in info_problems(info, meta)]
        if problems:
            return problems
        ds = DipaDataset(root, info, meta, None)
    problems += [f"meta/dipa.json: {e}" for e in sidecar.schema_errors(ds.meta)]
    if problems:
        return problems
    spec = ds.spec
    problems += [f"meta/dipa.json: {p}" for p in spec_problems(spec)]
    problems += sigma_problems(ds.sigma_history, len(ds.action_names))
    info = ds.info
    expected = dipa_features(spec.state_names, spec.action_names, spec.environment_state_names, ds.has_takeover)
    problems += _feature_problems(info["features"], expected)
    if info["total_episodes"] > 0:  # a new dataset has no statistics yet
        problems += _stats_problems(root, expected)
    task_indices = _task_indices(root, problems)
    side = {e["episode_index"]: e for e in ds.episodes_meta}
    if len(side) != len(ds.episodes_meta):
        problems.append("meta/dipa.json lists an episode twice")
    sigma_iters = [s["iteration"] for s in ds.sigma_history]
    if sigma_iters != list(range(1, len(sigma_iters) + 1)):
        problems.append(f"meta/dipa.json: Σ history iterations {sigma_iters} are not 1..K")
    if problems or not frames:
        return problems
    return _frame_problems(ds, expected, task_indices, side, sigma_iters)


def _frame_problems(ds, expected: dict, task_indices: set[int], side: dict, sigma_iters: list[int]) -> list[str]:
    root, info, problems = ds.root, ds.info, []
    frame_rules = rules.FrameRules.of(ds)
    episode_rows = _episode_rows(root, problems)
    if episode_rows is None:
        return problems
    if [r["episode_index"] for r in episode_rows] != list(range(len(episode_rows))):
        problems.append("meta/episodes: episode indices are not 0..N-1 without gaps")

    frames = {}  # episode_index -> (first index, length, iteration)
    operator_steps = {}  # episode_index -> intervention steps (a takeover dataset)
    total = 0
    for path in layout.parquet_files(root, layout.DATA_DIR):
        where = str(path.relative_to(root))
        table = _read_parquet(path, problems)
        if table is None:
            continue
        if table.num_rows == 0:
            problems.append(f"{where} holds no frames")
            continue
        column_problems = rules.column_problems(table, expected, where)
        if column_problems:
            problems += column_problems
            continue
        cols = {k: column_to_numpy(table.column(k), frame_rules.width(k)) for k in expected}
        problems += rules.frame_problems(cols, frame_rules, where) + rules.episode_problems(cols, frame_rules, where)
        bad_tasks = sorted(set(np.unique(cols["task_index"]).tolist()) - task_indices)
        if bad_tasks:
            problems.append(f"{where}: task indices {bad_tasks} are not in {layout.TASKS}")
        ep = cols["episode_index"]
        for lo, hi in rules.episode_bounds(ep):
            e = int(ep[lo])
            if e in frames:
                problems.append(f"{where}: episode {e} is split or repeated")
                continue
            if not np.array_equal(cols["frame_index"][lo:hi], np.arange(hi - lo)):
                problems.append(f"{where}: episode {e} frame_index is not 0..{hi - lo - 1}")
            if not np.array_equal(cols["index"][lo:hi], np.arange(cols["index"][lo], cols["index"][lo] + hi - lo)):
                problems.append(f"{where}: episode {e} index is not contiguous")
            if not np.allclose(cols["timestamp"][lo:hi], np.arange(hi - lo) / ds.fps, atol=1e-4):
                problems.append(f"{where}: episode {e} timestamps are not frame_index / fps")
            frames[e] = (int(cols["index"][lo]), hi - lo, int(cols[layout.ITERATION][lo]))
            if ds.has_takeover:
                operator_steps[e] = int(cols[layout.INTERVENTION][lo:hi].sum())
        total += len(ep)

    starts = sorted(frames.values())
    if starts and [s for s, _, _ in starts] != list(np.cumsum([0] + [n for _, n, _ in starts[:-1]])):
        problems.append("data: global frame index is not continuous across episodes")
    for row in episode_rows:
        got = frames.get(row["episode_index"])
        if got is None:
            problems.append(f"episode {row['episode_index']} has no frames in data/")
        elif (got[0], got[0] + got[1]) != (row["dataset_from_index"], row["dataset_to_index"]):
            problems.append(f"episode {row['episode_index']}: meta/episodes range "
                            f"{row['dataset_from_index']}:{row['dataset_to_index']} does not match data/ "
                            f"{got[0]}:{got[0] + got[1]}")
    if len(frames) != len(episode_rows):
        problems.append(f"data/ has {len(frames)} episodes but meta/episodes lists {len(episode_rows)}")
    if (info["total_episodes"], info["total_frames"]) != (len(episode_rows), total):
        problems.append(f"meta/info.json says {info['total_episodes']} episodes / {info['total_frames']} frames, "
                        f"the files hold {len(episode_rows)} / {total}")
    if sorted(side) != sorted(frames):
        problems.append(f"meta/dipa.json lists {len(side)} episodes, data/ holds {len(frames)}")
    for e, (_, length, iteration) in frames.items():
        entry = side.get(e)
        if entry and entry["length"] != length:
            problems.append(f"episode {e}: meta/dipa.json length {entry['length']} differs from data/ {length}")
    if ds.has_takeover:
        problems += _takeover_entry_problems(side, operator_steps)
    for it in {i for _, _, i in frames.values()}:
        if it not in sigma_iters:
            problems.append(f"iteration {it} has episodes but no Σ_{it} in the history")
    lengths = {e: length for e, (_, length, _) in frames.items()}
    return problems + _video_problems(ds, lengths)


def _video_problems(ds, lengths: dict[int, int]) -> list[str]:
    """Every episode's camera streams: a span as long as the episode, in a video file of the
    feature's frame size that lasts that long, and statistics per channel; no file under
    ``videos/`` that no episode plays from."""
    if not ds.video_keys:
        return []
    try:
        spans = ds.reader.video_spans()
    except DatasetError as err:
        return [str(err)]
    problems = []
    raw_stats = _read_stats(ds.root)
    for key in ds.video_keys:
        height, width, _ = ds.camera_shape(key)
        used: dict[int, float] = {}  # file number -> the latest end of a span in it
        for e, length in sorted(lengths.items()):
            span = spans.get(e, {}).get(key)
            if span is None:
                problems.append(f"episode {e} has no {key} stream in meta/episodes")
                continue
            number, lo, hi, _ = span
            if abs((hi - lo) - length / ds.fps) > video.TIMESTAMP_TOLERANCE_S:
                problems.append(f"episode {e}: its {key} span {lo:g} to {hi:g} s is not its {length} frames "
                                f"at {ds.fps} fps")
            used[number] = max(used.get(number, 0.0), hi)
        for number, end in sorted(used.items()):
            rel = layout.video_path(key, number)
            try:
                got_w, got_h, duration = video.probe(paths.inside(ds.root, rel.as_posix(), "meta/episodes"), str(rel))
            except DatasetError as err:
                problems.append(str(err))
                continue
            if (got_w, got_h) != (width, height):
                problems.append(f"{rel} has {got_w}×{got_h} frames, feature {key} is {width}×{height}")
            elif duration + video.TIMESTAMP_TOLERANCE_S < end:
                problems.append(f"{rel} lasts {duration:g} s, but an episode plays from it until {end:g} s")
        problems += [f"{layout.video_path(key, n)} is played by no episode"
                     for n in layout.video_numbers(ds.root, key) if n not in used]
        entry = raw_stats.get(key) if isinstance(raw_stats, dict) else None
        if lengths and not (isinstance(entry, dict)
                            and all(_per_channel(entry.get(n)) for n in ("min", "max", "mean", "std"))):
            problems.append(f"{layout.STATS}: {key} has no per-channel statistics (min, max, mean, std as [[[v]]] × 3)")
    return problems


def _read_stats(root: Path):
    try:
        return paths.read_json(root / layout.STATS)
    except DatasetError:
        return None


def _per_channel(value) -> bool:
    return (isinstance(value, list) and len(value) == 3
            and all(isinstance(c, list) and len(c) == 1 and isinstance(c[0], list) and len(c[0]) == 1
                    and _finite_numbers(c[0], 1) for c in value))


def _takeover_entry_problems(side: dict, operator_steps: dict[int, int]) -> list[str]:
    """A takeover episode's burden in meta/dipa.json must count its intervention steps."""
    return [f"episode {e}: meta/dipa.json counts {side[e]['takeover']['steps']} takeover steps, "
            f"data/ has {n} intervention steps"
            for e, n in sorted(operator_steps.items())
            if e in side and "takeover" in side[e] and side[e]["takeover"]["steps"] != n]


def check_valid(root: str | Path, *, frames: bool = True, meta: dict | None = None) -> None:
    """Raise a one-line ``DatasetError`` naming the first problem of the dataset at ``root``
    (read with ``meta`` as its sidecar, when given)."""
    problems = validate(root, frames=frames, meta=meta)
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise DatasetError(f"{root} is not valid: {problems[0]}{more}")
