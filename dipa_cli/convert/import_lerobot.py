"""Bring a plain LeRobot v3.0 dataset (no ``iteration``, no ``meta/dipa.json``) into dipa's format.

The task the data belongs to is declared with the import: an installed dipa task configured by
options, or a task file (``rollout.task_file``). The source's state and action names and fps
must then be the task's; a ``mode`` column holds the task's mode ids, or values mapped to its
modes by name through a mode table (``ModeLabel``s: the column value, the mode's name, whether
it is manual); without one, the task must have a single mode (``label_modes`` labels the others).
The dataset records that task, so the whole loop runs on it: ``train`` (which records the
method), ``update-disturbance``, ``evaluate`` and, where the task has an env, ``collect``.

Without a task, the dataset records none (task ``imported``): it can be looked at and exported,
not trained (``dataset.metadata.missing_task_advice`` says what to run). Then without mode labels the only honest
labelling is one manual mode covering every step, and a ``mode`` column is mapped through the
mode table in its order: the k-th label becomes mode k and the cycle is the table's order.

Either way every episode is iteration 1 with zero disturbance, the source's camera features
(``observation.images.<camera>``, dtype video) are kept as video features — their files copied
as they are, or decoded and encoded again when dipa does not write their codec — and so is
its ``robot_type``. What else the source holds (other features) is listed in ``left_out``.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa

from dipa_cli import limits
from dipa_cli.dataset import layout, paths, video
from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset
from dipa_cli.dataset.episode import IMPORTED, Episode
from dipa_cli.dataset.io_utils import column_to_numpy, read_parquet
from dipa_cli.dataset.metadata import DatasetMetadata
from dipa_cli.dataset.reader import DatasetReader
from dipa_cli.dataset.storage import new_folder
from dipa_cli.dataset.validate import check_valid, robot_type_problems, spec_problems
from dipa_cli.errors import DatasetError

NO_TASK = "imported"
"""The task name of a dataset imported without a task: it names no installed task."""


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


def _mode_feature(source: Path, features: dict, mode_table: Sequence[ModeLabel] | None,
                  task_ids: bool = False) -> bool:
    """Whether ``mode`` is read from the data: refuses a mode column without a table (unless
    it holds a task's mode ids, ``task_ids``) and a table without a mode column."""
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
    if not mode_table and not task_ids:
        raise DatasetError(f"{source} has a {layout.MODE} column; give its mode table, one --mode "
                           f"VALUE=NAME:manual|auto per value it holds")
    values = [label.value for label in mode_table or ()]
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
    videos: list[dict[str, video.VideoSegment]] = field(default_factory=list)
    """Per episode, where its frames of each camera are in the source (feature key → segment)."""
    cameras: dict[str, tuple[int, int]] = field(default_factory=dict)
    """Camera name → (height, width) of the source's video features."""
    reencode: tuple[str, ...] = ()
    """The video features whose codec dipa does not write (``video.CODECS``): decoded and encoded again."""
    robot_type: str | None = None
    left_out: list[str] = field(default_factory=list)
    """The source's features that are not carried over."""

    def kept(self, episodes: Sequence[int]) -> "LeRobotSource":
        """The same source with only ``episodes`` (positions in ``episodes``), without modes."""
        return replace(self, episodes=[self.episodes[e] for e in episodes], modes=None,
                       videos=[self.videos[e] for e in episodes])


def _cameras(source: Path, features: dict) -> tuple[dict[str, tuple[int, int]], tuple[str, ...]]:
    """The camera name → (height, width) of the source's video features, and those of them
    whose codec dipa does not write; a camera dipa cannot keep is refused, naming what to do."""
    cameras, reencode = {}, []
    for key, feature in features.items():
        dtype = feature.get("dtype") if isinstance(feature, dict) else None
        if dtype == "image":
            raise DatasetError(f"{source}: camera feature {key} is stored as images, dipa keeps cameras as video; "
                               f"convert it first: `lerobot-edit-dataset --repo_id local/source --root {source} "
                               f"--new_root {source}-video --operation.type convert_image_to_video`")
        if dtype != "video":
            continue
        name, shape = layout.camera_of(key), feature.get("shape")
        if name is None:
            raise DatasetError(f"{source}: camera feature {key!r} is not observation.images.<camera> (a camera name "
                               f"of letters, digits, '_' and '-'), the only name dipa keeps cameras under")
        if not (isinstance(shape, list) and len(shape) == 3 and all(type(v) is int for v in shape) and shape[2] == 3):
            raise DatasetError(f"{source}: camera feature {key} has shape {shape!r}, expected [height, width, 3]")
        try:
            video.check_frame_size(shape[1], shape[0])
        except DatasetError as err:
            raise DatasetError(f"{source}: camera feature {key}: {err}") from None
        cameras[name] = (shape[0], shape[1])
        if video.codec_of(feature) not in video.CODECS:
            reencode.append(key)
    return cameras, tuple(reencode)


def read_lerobot(source: str | Path, out: str | Path, mode_table: Sequence[ModeLabel] | None = None, *,
                 relabel: bool = False, mode_ids: dict[int, int] | None = None) -> LeRobotSource:
    """Read the LeRobot dataset ``source`` for import into the new dataset ``out`` (refused
    when ``out`` is inside it or exists); its ``mode`` column through ``mode_table`` when it has
    one (mode k for the k-th label, or ``mode_ids``: column value → mode id), or not at all with
    ``relabel`` (the caller labels the modes)."""
    source, out = Path(source), Path(out)
    info = _read_info(source)
    if out.resolve().is_relative_to(source.resolve()):
        raise DatasetError(f"{out} is inside {source}; import writes a new dataset beside its source")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} already exists; import writes a new dataset")
    features = info["features"]
    state_dim, state_names = _vector_feature(source, features, layout.STATE)
    action_dim, action_names = _vector_feature(source, features, layout.ACTION)
    with_modes = not relabel and _mode_feature(source, features, mode_table, mode_ids is not None)
    environment_dim, environment_names = 0, []
    if layout.ENVIRONMENT_STATE in features:
        environment_dim, environment_names = _vector_feature(source, features, layout.ENVIRONMENT_STATE)
        environment_names = environment_names or [f"environment_state_{i}" for i in range(environment_dim)]
    mode_ids = ({label.value: i for i, label in enumerate(mode_table)} if mode_ids is None else mode_ids) \
        if with_modes else {}
    robot_type = info.get("robot_type")
    problems = robot_type_problems(robot_type)
    if problems:
        raise DatasetError(f"{source}/{layout.INFO}: {problems[0]}")
    cameras, reencode = _cameras(source, features)
    segments = DatasetReader(DatasetMetadata(source, info, {}), locked=True).video_segments() if cameras else {}
    for path in {segment.path for per_key in segments.values() for segment in per_key.values()}:
        with video.open_video(path, str(source)):  # refused before anything is copied
            pass
    columns = [layout.STATE, layout.ACTION, "episode_index"] + ([layout.MODE] if with_modes else [])
    columns += [layout.ENVIRONMENT_STATE] if environment_dim else []
    carried = set(columns) | set(layout.LEROBOT_DEFAULT_FEATURES) | {layout.video_key(c) for c in cameras}
    episodes, modes, videos = [], [], []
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
            if cameras:
                index = int(ep_index[lo])
                if index not in segments:
                    raise DatasetError(f"{source}: meta/episodes gives episode {index} no camera frames")
                videos.append(segments[index])
            else:
                videos.append({})
    if not episodes:
        raise DatasetError(f"{source} holds no frames")
    return LeRobotSource(root=source, fps=info.get("fps"),
                         state_names=(state_names or [f"state_{i}" for i in range(state_dim)]) + environment_names,
                         action_names=action_names or [f"action_{i}" for i in range(action_dim)], episodes=episodes,
                         environment_state_names=environment_names, modes=modes if with_modes else None,
                         videos=videos, cameras=cameras, reencode=reencode, robot_type=robot_type,
                         left_out=[key for key in features if key not in carried])


REENCODE_BYTES = 256 * 1024 * 1024
"""At most this many bytes of decoded frames are held at once when cameras are encoded again."""


def write_imported(source: LeRobotSource, out: str | Path, spec: DatasetSpec, modes: list[np.ndarray]) -> DipaDataset:
    """A new dipa dataset at ``out`` holding ``source``'s episodes with these per-step ``modes``
    (iteration 1, zero disturbance) and their camera streams, written whole or not at all: it
    must pass ``validate`` before it takes the name ``out``."""
    problems = spec_problems(spec)
    if problems:
        raise DatasetError(f"{source.root} cannot be imported: {problems[0]}")
    episodes = [Episode(state=state, action=action, disturbance=np.zeros_like(action), mode=mode, iteration=1,
                        operator_kind=IMPORTED, operator_id=f"lerobot:{source.root.name}", success=False,
                        videos={} if source.reencode else videos)
                for (state, action), mode, videos in zip(source.episodes, modes, source.videos)]
    frame_bytes = sum(h * w * 3 for h, w in source.cameras.values())
    with new_folder(Path(out)) as staging:
        with DipaDataset.create(staging, spec, cameras=source.cameras) as ds:
            if not source.reencode:
                ds.append_episodes(episodes)
            else:  # decoded a few episodes at a time
                batch: list[Episode] = []
                for e, (ep, videos) in enumerate(zip(episodes, source.videos)):
                    ep.images = {key: video.decode(segment, len(ep), source.fps, ds.camera_shape(key),
                                                   f"{source.root}: episode {e}")
                                 for key, segment in videos.items()}
                    batch.append(ep)
                    if sum(len(e) for e in batch) * frame_bytes >= REENCODE_BYTES:
                        ds.append_episodes(batch)
                        batch = []
                ds.append_episodes(batch)
                ds.compact()
        check_valid(staging)
    return DipaDataset.open(out)


def load_import_task(name: str, options: dict):
    """The installed dipa task ``name`` configured with ``options``, which imported data belongs to."""
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import load_task

    try:
        return load_task(name, **options)
    except TaskConfigError as err:
        raise DatasetError(str(err)) from None


def task_modes(task, mode_table: Sequence[ModeLabel] | None) -> dict[int, int]:
    """Mode column value → the task's mode id: through ``mode_table``, whose names must be the
    task's modes (and manual where the task's are), or the task's own ids without one."""
    modes = {mode.name: mode for mode in task.modes}
    if not mode_table:
        return {mode.id: mode.id for mode in task.modes}
    ids = {}
    for label in mode_table:
        mode = modes.get(label.name)
        if mode is None:
            raise DatasetError(f"--mode {label.value}={label.name}: task {task.name} has no mode {label.name!r}; "
                               f"its modes: {', '.join(modes)}")
        if mode.manual != label.manual:
            raise DatasetError(f"--mode {label.value}={label.name}: in task {task.name}, {label.name} is "
                               f"{'manual' if mode.manual else 'automatic'}")
        ids[label.value] = mode.id
    return ids


def check_fits_task(read: LeRobotSource, task) -> None:
    """The source must have the task's state and action names (in its order) and fps."""
    robot = [n for n in read.state_names if n not in read.environment_state_names]
    for what, theirs, ours in (("observation.state names", robot, list(task.robot_state_names)),
                               ("observation.environment_state names", read.environment_state_names,
                                list(task.environment_state_names)),
                               ("action names", read.action_names, list(task.action_names))):
        if theirs != ours:
            raise DatasetError(f"{read.root}: its {what} {theirs} are not task {task.name}'s {ours}")
    if read.fps != task.fps:
        raise DatasetError(f"{read.root} was recorded at {read.fps} fps, task {task.name} runs at {task.fps}")


@dataclass
class ImportResult:
    dataset: DipaDataset
    left_out: list[str]
    """The source's features not carried over."""


def import_lerobot(source: str | Path, out: str | Path, *, task=None, task_option: str | None = None,
                   mode_name: str = "manual", task_name: str | None = None,
                   mode_table: Sequence[ModeLabel] | None = None) -> ImportResult:
    """A new dipa dataset at ``out`` with the episodes of the LeRobot dataset ``source``, of
    ``task`` (a configured dipa task; ``task_option``: how the command line named it, for
    messages) or of none (see the module docstring); its ``mode`` column, if it has one, read
    through ``mode_table`` or as the task's mode ids, otherwise one manual mode (named
    ``mode_name`` without a task)."""
    if task is not None:
        read = read_lerobot(source, out, mode_table, mode_ids=task_modes(task, mode_table))
        check_fits_task(read, task)
        if read.modes is None and len(task.modes) > 1:
            raise DatasetError(f"{read.root} has no {layout.MODE} column and task {task.name} has "
                               f"{len(task.modes)} modes ({', '.join(m.name for m in task.modes)}); label them with "
                               f"`dipa dataset label-modes {shlex.quote(str(read.root))} --rules FILE "
                               f"{task_option or f'--task {task.name}'} --out {shlex.quote(str(out))}`")
        spec = replace(DatasetSpec.from_task(task), robot_type=read.robot_type or task.robot_type)
    else:
        read = read_lerobot(source, out, mode_table)
        if read.modes is not None:
            table = [{"id": i, "name": label.name, "manual": label.manual} for i, label in enumerate(mode_table)]
            labelling = {"mode column": {str(label.value): i for i, label in enumerate(mode_table)}}
        else:
            table, labelling = [{"id": 0, "name": mode_name, "manual": True}], "single manual mode"
        spec = DatasetSpec(task_name=NO_TASK if task_name is None else task_name,
                           task_config={"source": str(read.root.resolve()), "labelling": labelling},
                           modes=table, cycle=[m["id"] for m in table], state_names=read.state_names,
                           action_names=read.action_names, fps=read.fps,
                           environment_state_names=read.environment_state_names, robot_type=read.robot_type)
    modes = read.modes if read.modes is not None else [np.zeros(len(state), np.int64) for state, _ in read.episodes]
    return ImportResult(write_imported(read, out, spec, modes), read.left_out)
