"""``DipaDataset``: create, open, append to and read a dipa dataset (see ``layout``)."""

from __future__ import annotations

import contextlib
import json
import shutil
import socket
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dipa_cli import limits
from dipa_cli.dataset import layout, paths, sidecar, stats, video
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.storage import Transaction, WriterLock, dumps_json, reading, roll_forward
from dipa_cli.errors import DatasetError


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@dataclass(frozen=True)
class DatasetSpec:
    """What a new dataset is for: the task, its mode table and the vector layouts."""

    task_name: str
    task_config: dict[str, Any]
    modes: list[dict[str, Any]]
    cycle: list[int]
    state_names: list[str]
    action_names: list[str]
    fps: int
    method: str | None = None
    takeover: bool = False
    """The dataset records who acted and the operator's intent (``layout.TAKEOVER_FEATURES``)."""
    environment_state_names: list[str] = field(default_factory=list)
    """The state names (in ``state_names`` order) stored as ``observation.environment_state``."""

    @classmethod
    def from_task(cls, task, method: str | None = None, takeover: bool = False) -> "DatasetSpec":
        return cls(task_name=task.name, task_config=task.config, modes=[m.to_dict() for m in task.modes],
                   cycle=list(task.cycle), state_names=list(task.state_names),
                   action_names=list(task.action_names), fps=int(task.fps), method=method,
                   environment_state_names=list(task.environment_state_names), takeover=takeover)


def state_split(state_names: Sequence[str], environment_state_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """The positions in the state vector of the robot's dimensions and of the environment's."""
    environment = set(environment_state_names)
    robot = np.array([i for i, n in enumerate(state_names) if n not in environment], np.int64)
    return robot, np.array([i for i, n in enumerate(state_names) if n in environment], np.int64)


def environment_names_problems(state_names, environment_names) -> list[str]:
    """The environment state names must be some of the state names, in their order, and leave
    at least one for the robot's own state."""
    if not (isinstance(environment_names, list) and all(isinstance(n, str) for n in environment_names)):
        return ["the environment state names must be a list of strings"]
    wanted = set(environment_names)
    if [n for n in state_names if n in wanted] != environment_names:
        return ["the environment state names must be state names, each once, in the state's order"]
    if len(environment_names) == len(state_names):
        return ["every state name is an environment state name; observation.state needs at least one"]
    return []


def dipa_features(state_names: Sequence[str], action_names: Sequence[str],
                  environment_state_names: Sequence[str] = (), takeover: bool = False) -> dict[str, dict]:
    vec = lambda names: {"dtype": "float32", "shape": [len(names)], "names": list(names)}  # noqa: E731
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    robot, environment = state_split(state_names, environment_state_names)
    states = {layout.STATE: vec([state_names[i] for i in robot])}
    if len(environment):
        states[layout.ENVIRONMENT_STATE] = vec([state_names[i] for i in environment])
    features = {
        **states,
        layout.ACTION: vec(action_names),
        layout.DISTURBANCE: vec(action_names),
        layout.MODE: scalar("int64"),
        layout.ITERATION: scalar("int64"),
    }
    if takeover:
        features |= {layout.INTERVENTION: scalar("bool"), layout.OPERATOR_MODE: scalar("int64"),
                     layout.OPERATOR_ACTION: vec(action_names)}
    return features | {
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


def with_cameras(features: dict[str, dict], cameras: dict[str, tuple[int, int]]) -> dict[str, dict]:
    """``features`` with a video feature per camera (name → (height, width)) after dipa's own and
    before LeRobot's default ones, where ``LeRobotDatasetMetadata.create`` puts a recording's."""
    own = {k: f for k, f in features.items() if k not in layout.LEROBOT_DEFAULT_FEATURES}
    defaults = {k: f for k, f in features.items() if k in layout.LEROBOT_DEFAULT_FEATURES}
    return own | {layout.video_key(name): video.feature(h, w) for name, (h, w) in cameras.items()} | defaults


def _vector_column(values: np.ndarray, dtype) -> pa.Array:
    values = np.ascontiguousarray(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), dtype), values.shape[1])


def column_to_numpy(column: pa.ChunkedArray | pa.Array, width: int | None) -> np.ndarray:
    """A parquet column as numpy: (T,) for scalars, (T, width) for list columns."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or pa.types.is_large_list(column.type):
        flat = column.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(column), width)
    return column.to_numpy(zero_copy_only=False)


class DipaDataset:
    """A LeRobot v3.0 dataset with DIPA's per-step fields and ``meta/dipa.json``.

    Open with ``DipaDataset.open(root)`` (read-only) or ``DipaDataset.open(root, write=True)``;
    make a new one with ``DipaDataset.create(root, spec)``. Writers hold an exclusive lock
    until ``close()``; every append is one atomic commit (see ``storage``).
    """

    def __init__(self, root: Path, info: dict, meta: dict, lock: WriterLock | None):
        self.root = root
        self.info = info
        self.meta = meta
        self._lock = lock
        self._written: list[tuple[int, pa.Table, pa.Table]] = []  # (file number, data, episodes) this session
        # the writer holds the lock, so nobody else changes these between its appends
        self._next_number: int | None = None
        self._next_video_number: dict[str, int] = {}
        self._stats: dict | None = None

    # -- construction -----------------------------------------------------------------

    @classmethod
    def create(cls, root: str | Path, spec: DatasetSpec, *, task_string: str | None = None,
               sigma_history: list[dict] | None = None,
               cameras: dict[str, tuple[int, int]] | None = None) -> "DipaDataset":
        """A new, empty dataset; ``sigma_history`` replaces the initial Σ_1 = 0 (a merge keeps its sources');
        ``cameras`` (name → (height, width)) adds a video feature ``observation.images.<name>`` each."""
        root = Path(root)
        cameras = cameras or {}
        for name, (height, width) in cameras.items():
            if layout.camera_of(layout.video_key(name)) is None:
                raise DatasetError(f"camera name {name!r} is not letters, digits, '_' and '-'")
            video.check_frame_size(width, height)
        if (root / layout.INFO).exists() or (root.exists() and any(root.iterdir())):
            raise DatasetError(f"{root} already exists and is not empty; open it or choose another folder")
        if spec.fps <= 0:
            raise DatasetError(f"fps must be positive, got {spec.fps}")
        meta = sidecar.new_sidecar(spec)
        if sigma_history is not None:
            meta["sigma_history"] = sigma_history
        sidecar.validate_sidecar(meta)
        info = {
            "codebase_version": layout.CODEBASE_VERSION,
            "robot_type": None,
            "total_episodes": 0,
            "total_frames": 0,
            "total_tasks": 1,
            "chunks_size": layout.CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": spec.fps,
            "splits": {},
            "data_path": layout.DATA_PATH,
            "video_path": layout.VIDEO_PATH if cameras else None,
            "features": with_cameras(dipa_features(spec.state_names, spec.action_names,
                                                   spec.environment_state_names, spec.takeover), cameras),
        }
        root.mkdir(parents=True, exist_ok=True)
        lock = WriterLock(root)
        lock.acquire()
        try:
            tx = Transaction(root)
            _write_tasks(tx.stage_path(layout.TASKS), task_string or spec.task_name)
            tx.stage_bytes(layout.SIDECAR, dumps_json(meta))
            tx.stage_bytes(layout.INFO, dumps_json(info))  # info.json last: it marks a dataset
            tx.commit()
        except BaseException:
            lock.release()
            raise
        return cls(root, info, meta, lock)

    @classmethod
    def open(cls, root: str | Path, *, write: bool = False) -> "DipaDataset":
        """Open for reading, or with ``write`` for appending (the writer lock is taken, an
        interrupted commit finished and leftovers swept). Either way the folder is checked
        first: no links, metadata of the right types and sizes; a writer also checks that
        every data file is present and readable."""
        root = Path(root)
        check_is_dipa_dataset(root)
        if write:
            lock = WriterLock(root)
            lock.acquire()
            try:
                roll_forward(root)
                info, meta = _load_metadata(root)
                _check_files(root, info)
                dataset = cls(root, info, meta, lock)
                dataset._stats = dataset._load_stats()
                dataset.task_string()
            except BaseException:
                lock.release()
                raise
            return dataset
        with reading(root):
            info, meta = _load_metadata(root)
        return cls(root, info, meta, None)

    def close(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "DipaDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- metadata ---------------------------------------------------------------------

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def task_name(self) -> str:
        return self.meta["task"]["name"]

    @property
    def task_config(self) -> dict:
        return self.meta["task"]["config"]

    @property
    def method(self) -> str | None:
        return self.meta["method"]

    @property
    def modes(self) -> list[dict]:
        return self.meta["modes"]

    @property
    def manual_modes(self) -> list[int]:
        return [m["id"] for m in self.modes if m["manual"]]

    @property
    def cycle(self) -> list[int]:
        return self.meta["cycle"]

    @property
    def state_names(self) -> list[str]:
        return self.meta["state_names"]

    @property
    def environment_state_names(self) -> list[str]:
        return self.meta["environment_state_names"]

    @property
    def action_names(self) -> list[str]:
        return self.meta["action_names"]

    @property
    def has_takeover(self) -> bool:
        """Whether the dataset records who acted and the operator's intent on every step."""
        return layout.INTERVENTION in self.info["features"]

    @property
    def spec(self) -> DatasetSpec:
        return DatasetSpec(task_name=self.task_name, task_config=self.task_config, modes=self.modes,
                           cycle=self.cycle, state_names=self.state_names, action_names=self.action_names,
                           fps=self.fps, method=self.method, takeover=self.has_takeover,
                           environment_state_names=self.environment_state_names)

    @property
    def video_keys(self) -> list[str]:
        """Feature keys of the camera streams (``observation.images.<camera>``), in info.json's order."""
        return [k for k, f in self.info["features"].items() if isinstance(f, dict) and f.get("dtype") == "video"]

    def camera_shape(self, key: str) -> tuple[int, int, int]:
        return tuple(self.info["features"][key]["shape"])

    @property
    def camera_codec(self) -> str | None:
        """The encoder of the camera streams (``video.CODECS``), None before the first is written."""
        features = self.info["features"]
        return next((codec for key in self.video_keys if (codec := video.codec_of(features[key]))), None)

    @property
    def num_episodes(self) -> int:
        return int(self.info["total_episodes"])

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def episodes_meta(self) -> list[dict]:
        return self.meta["episodes"]

    @property
    def sigma_history(self) -> list[dict]:
        return self.meta["sigma_history"]

    @property
    def iterations(self) -> list[int]:
        """Iterations that have at least one episode, ascending."""
        return sorted({e["iteration"] for e in self.episodes_meta})

    def sigma(self, iteration: int) -> np.ndarray | None:
        """Σ_k for collecting iteration k, or None when it has not been estimated yet."""
        for entry in self.sigma_history:
            if entry["iteration"] == iteration:
                return np.asarray(entry["sigma"], np.float64)
        return None

    # -- writing ----------------------------------------------------------------------

    def _require_writer(self, call: str) -> None:
        if self._lock is None:
            raise DatasetError(f"{self.root} was opened read-only; use DipaDataset.open(root, write=True) to {call}")

    def append_episode(self, episode: Episode) -> int:
        """Append one episode atomically; returns its episode index."""
        return self.append_episodes([episode])[0]

    def append_episodes(self, episodes: Sequence[Episode], *, provenance: Sequence[dict] | None = None) -> list[int]:
        """Append episodes in one atomic commit (one data file); returns their indices.

        ``provenance``: the episodes' ``meta/dipa.json`` entries from another dataset (a merge),
        kept but for the new ``episode_index``; by default they are made here and now. In a
        dataset with cameras every episode brings each camera's frames (``Episode.images``,
        encoded here) or its encoded stream (``Episode.videos``, copied), and the video files
        land in the same commit."""
        self._require_writer("append episodes")
        if not episodes:
            return []
        if provenance is not None and len(provenance) != len(episodes):
            raise DatasetError(f"{len(provenance)} provenance entries for {len(episodes)} episodes")
        for ep in episodes:
            self._check_episode(ep)
        if self._next_number is None:
            self._next_number = self._scan_next_file_number()
        if not self.video_keys:
            return self._append(episodes, provenance, self._next_number, None)
        with video.scratch_folder() as scratch:
            return self._append(episodes, provenance, self._next_number, Path(scratch))

    def _append(self, episodes: Sequence[Episode], provenance: Sequence[dict] | None, number: int,
                scratch: Path | None) -> list[int]:
        first_episode, first_frame = self.num_episodes, self.num_frames
        chunk, file = layout.chunk_and_file(number)
        spans, video_files, features = self._stage_videos(episodes, scratch)
        tables, rows, entries, ep_stats = [], [], [], []
        frame = first_frame
        for i, ep in enumerate(episodes):
            index = first_episode + i
            cols = self._frame_columns(ep, index, frame)
            table = self._frames_table(cols)
            ep_stats.append(stats.episode_stats(cols) | {key: span[3] for key, span in spans[i].items()})
            rows.append(self._episode_row(index, len(ep), chunk, file, frame, ep_stats[-1], spans[i]))
            entries.append(self.sidecar_entry(ep, index) if provenance is None
                           else {**provenance[i], "episode_index": index})
            tables.append(table)
            frame += len(ep)

        info = dict(self.info, total_episodes=first_episode + len(episodes), total_frames=frame,
                    splits={"train": f"0:{first_episode + len(episodes)}"}, features=features)
        meta = dict(self.meta, episodes=self.meta["episodes"] + entries)
        new_stats = stats.aggregate(([self._stats] if self._stats else []) + ep_stats)

        data_table, episodes_table = pa.concat_tables(tables), _episodes_table(rows)
        self._commit_files(number, data_table, episodes_table, new_stats, meta, info, videos=video_files)
        self._next_number = number + 1
        self._written.append((number, data_table, episodes_table))
        return list(range(first_episode, first_episode + len(episodes)))

    def _stage_videos(self, episodes: Sequence[Episode], scratch: Path | None):
        """The camera streams of ``episodes`` as files to commit: frames (``Episode.images``) are
        encoded into one new file per camera, streams already encoded (``Episode.videos``, a
        merge) are copied file by file. Returns each episode's spans (key → (file number, from,
        to, stats)), the files ((final path, source, whether to move it)) and the features with
        every video feature's ``info``."""
        spans: list[dict] = [{} for _ in episodes]
        files: list[tuple[Path, Path, bool]] = []
        features = self.info["features"]
        for key in self.video_keys:
            if key not in self._next_video_number:
                self._next_video_number[key] = max(layout.video_numbers(self.root, key), default=-1) + 1
            if all(key in ep.images for ep in episodes):
                number = self._next_video_number[key]
                self._next_video_number[key] += 1
                path, block_stats = video.encode([ep.images[key] for ep in episodes], self.fps, scratch,
                                                 self.camera_codec or video.DEFAULT_CODEC)
                offset = 0
                for i, ep in enumerate(episodes):
                    spans[i][key] = (number, offset / self.fps, (offset + len(ep)) / self.fps, block_stats[i])
                    offset += len(ep)
                files.append((layout.video_path(key, number), path, True))
            else:
                numbers: dict[Path, int] = {}
                if not all(key in ep.videos for ep in episodes):
                    raise DatasetError(f"episode refused, nothing written: of the episodes of one commit, some carry "
                                       f"{key} frames and some an encoded stream")
                for i, ep in enumerate(episodes):
                    segment = ep.videos[key]
                    if segment.path not in numbers:
                        numbers[segment.path] = self._next_video_number[key]
                        self._next_video_number[key] += 1
                        files.append((layout.video_path(key, numbers[segment.path]), segment.path, False))
                    spans[i][key] = (numbers[segment.path], segment.from_timestamp, segment.to_timestamp,
                                     segment.stats)
            if "info" not in features[key]:
                features = {**features, key: {**features[key], "info": video.info(files[-1][1])}}
        return spans, files, features

    def _video_spans(self) -> dict[int, dict[str, tuple[int, float, float, dict]]]:
        """Each episode's span in the video files, per camera: (file number, from, to, stats),
        read from ``meta/episodes`` and checked to name a file that LeRobot's layout allows."""
        keys = self.video_keys
        if not keys:
            return {}
        names = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
        spans: dict[int, dict] = {}
        for path in layout.parquet_files(self.root, layout.EPISODES_DIR):
            where = path.relative_to(self.root)
            table = read_parquet(path)
            wanted = [f"videos/{key}/{n}" for key in keys for n in names]
            missing = [c for c in wanted if c not in table.column_names]
            if missing:
                raise DatasetError(f"{where}: column {missing[0]} is missing; run `dipa dataset validate`")
            for row in table.to_pylist():
                index = row.get("episode_index")
                per_key = {}
                for key in keys:
                    chunk, file, lo, hi = (row[f"videos/{key}/{n}"] for n in names)
                    if not (type(chunk) is int and type(file) is int and 0 <= chunk and 0 <= file < layout.CHUNKS_SIZE
                            and isinstance(lo, float) and isinstance(hi, float) and 0 <= lo < hi < 1e9):
                        raise DatasetError(f"{where}: episode {index}: videos/{key} names no file and span "
                                           f"(chunk {chunk!r}, file {file!r}, {lo!r} to {hi!r} s); "
                                           f"run `dipa dataset validate`")
                    try:
                        ep_stats = {n: np.asarray(row[f"stats/{key}/{n}"], np.float64 if n != "count" else np.int64)
                                    for n in ("min", "max", "mean", "std", "count", *stats.QUANTILES)
                                    if f"stats/{key}/{n}" in row}
                    except (ValueError, TypeError):
                        raise DatasetError(f"{where}: episode {index}: stats/{key} are not numbers") from None
                    per_key[key] = (layout.file_number(chunk, file), lo, hi, ep_stats)
                spans[index] = per_key
        return spans

    def video_segments(self) -> dict[int, dict[str, video.VideoSegment]]:
        """Each episode's camera streams: episode index → feature key → where its frames are."""
        return {index: {key: video.VideoSegment(
                    paths.inside(self.root, layout.video_path(key, number).as_posix(), "meta/episodes"),
                    lo, hi, ep_stats)
                    for key, (number, lo, hi, ep_stats) in per_key.items()}
                for index, per_key in self._video_spans().items()}

    def episode_frames(self, episode: Episode, key: str) -> np.ndarray:
        """The (T, H, W, 3) uint8 frames of camera ``key`` of an episode read from this dataset."""
        return video.decode(episode.videos[key], len(episode), self.fps, self.camera_shape(key),
                            f"episode {episode.index}")

    def set_sigma(self, iteration: int, sigma, *, full_covariance: bool, provenance: dict) -> None:
        """Record Σ_k (replacing an earlier estimate for the same k)."""
        self._require_writer("record a disturbance level")
        sigma = np.asarray(sigma, np.float64)
        if not np.all(np.isfinite(sigma)):
            raise DatasetError("Σ has non-finite entries; nothing recorded")
        a = len(self.action_names)
        if sigma.shape != ((a, a) if full_covariance else (a,)):
            raise DatasetError(f"Σ has shape {sigma.shape}, expected {(a, a) if full_covariance else (a,)}")
        last = max((e["iteration"] for e in self.sigma_history), default=0)
        if iteration > last + 1:
            raise DatasetError(f"Σ_{iteration} cannot be recorded before Σ_{last + 1}")
        entry = {"iteration": iteration, "sigma": sigma.tolist(), "full_covariance": full_covariance,
                 "provenance": {"created": utc_now(), "host": socket.gethostname(), **provenance}}
        history = [e for e in self.sigma_history if e["iteration"] != iteration] + [entry]
        history.sort(key=lambda e: e["iteration"])
        meta = dict(self.meta, sigma_history=history)
        sidecar.validate_sidecar(meta)
        tx = Transaction(self.root)
        tx.stage_bytes(layout.SIDECAR, dumps_json(meta))
        tx.commit()
        self.meta = meta

    @property
    def workload(self) -> list[dict]:
        """The NASA-TLX ratings recorded after collections (``operators/tlx.py``), oldest first."""
        return self.meta.get("workload", [])

    def record_workload(self, entries: Sequence[dict]) -> None:
        """Add ``workload`` entries (``tlx.workload_entry``) to ``meta/dipa.json`` in one commit."""
        self._require_writer("record workload ratings")
        meta = dict(self.meta, workload=self.workload + [dict(e) for e in entries])
        sidecar.validate_sidecar(meta)
        tx = Transaction(self.root)
        tx.stage_bytes(layout.SIDECAR, dumps_json(meta))
        tx.commit()
        self.meta = meta

    def record_artifacts(self, folder: Path) -> None:
        """List the files now under ``folder`` (in ``dipa/``, written outside commits, e.g. by
        training) in the content manifest, in one commit."""
        self._require_writer("record artifacts")
        tx = Transaction(self.root)
        tx.record(Path(folder).relative_to(self.root))
        tx.commit()

    def compact(self) -> None:
        """Merge the files this writer appended into one data and one episodes file, as
        LeRobot's own writer leaves them; one atomic commit. Collection calls it at the end.
        When the dataset would still hold more than ``limits.MAX_LOOSE_FILES`` data files (left
        by collections that were killed before their end), every file is merged."""
        self._require_writer("compact")
        if len(self._written) > 1:
            self._merge(self._written)
        if len(layout.parquet_files(self.root, layout.DATA_DIR)) > limits.MAX_LOOSE_FILES:
            self.compact_all()

    def compact_all(self) -> int:
        """Merge every data and episodes file of the dataset into one of each (for folders
        left with many files, e.g. by interrupted collections); returns the former file count."""
        self._require_writer("compact")
        data_files = layout.parquet_files(self.root, layout.DATA_DIR)
        episode_files = {p.relative_to(self.root / layout.EPISODES_DIR): p
                         for p in layout.parquet_files(self.root, layout.EPISODES_DIR)}
        files = []
        for path in data_files:
            rel = path.relative_to(self.root / layout.DATA_DIR)
            if rel not in episode_files:
                raise DatasetError(f"{path} has no matching file under meta/episodes; run `dipa dataset validate`")
            number = layout.file_number(int(rel.parent.name.split("-")[1]), int(rel.stem.split("-")[1]))
            files.append((number, read_parquet(path), read_parquet(episode_files[rel])))
        if len(files) > 1:
            self._merge(files)
        return len(files)

    def _merge(self, files: list[tuple[int, pa.Table, pa.Table]]) -> None:
        number = files[0][0]
        chunk, file = layout.chunk_and_file(number)
        data = pa.concat_tables([d for _, d, _ in files])
        episodes = pa.concat_tables([e for _, _, e in files], promote_options="default")
        for col, value in (("data/chunk_index", chunk), ("data/file_index", file),
                           ("meta/episodes/chunk_index", chunk), ("meta/episodes/file_index", file)):
            episodes = episodes.set_column(episodes.schema.get_field_index(col), col,
                                           pa.array(np.full(episodes.num_rows, value, np.int64)))
        tx = Transaction(self.root)
        write_data_file(data, tx.stage_path(layout.data_path(number)))
        _write_episodes_file(episodes, tx.stage_path(layout.episodes_path(number)))
        for other, _, _ in files[1:]:
            tx.stage_delete(layout.data_path(other))
            tx.stage_delete(layout.episodes_path(other))
        tx.commit()
        self._written = [(number, data, episodes)]

    def drop_episodes(self, episode_ids: Sequence[int]) -> None:
        """Remove episodes in one atomic commit: the remaining ones keep their order and data
        and are renumbered as LeRobot expects (``episode_index`` 0..N-1, ``index`` and
        ``dataset_from/to_index`` contiguous), in one data and one episodes file; their
        ``meta/dipa.json`` entries, ``info.json`` totals and the statistics follow.
        Unknown ids, or all of them, are refused before anything is written."""
        self._require_writer("drop episodes")
        drop = sorted(set(int(i) for i in episode_ids))
        unknown = [i for i in drop if not 0 <= i < self.num_episodes]
        if unknown:
            raise DatasetError(f"{self.root} has episodes 0..{self.num_episodes - 1}; no episode "
                               f"{', '.join(map(str, unknown))}; nothing was dropped")
        if len(drop) == self.num_episodes:
            raise DatasetError(f"dropping every episode of {self.root} would leave an empty dataset; "
                               f"nothing was dropped")
        if not drop:
            return
        files = layout.parquet_files(self.root, layout.DATA_DIR)
        numbers = [layout.numbered_file(path) for path in files]
        data = pa.concat_tables([read_parquet(path) for path in files])
        old_index = column_to_numpy(data.column("episode_index"), None)
        kept = ~np.isin(old_index, drop)
        data = data.filter(pa.array(kept))
        old_index = old_index[kept]
        renumbered = np.cumsum(np.r_[0, np.diff(old_index) != 0]).astype(np.int64)
        for name, values in (("episode_index", renumbered), ("index", np.arange(len(renumbered), dtype=np.int64))):
            data = data.set_column(data.schema.get_field_index(name), name, pa.array(values))

        number = min(numbers)
        chunk, file = layout.chunk_and_file(number)
        widths = {name: feature["shape"][0] if feature.get("names") else None  # vectors have names
                  for name, feature in self.info["features"].items()}
        columns = {name: column_to_numpy(data.column(name), widths[name]) for name in data.column_names}
        bounds = np.r_[0, np.flatnonzero(np.diff(renumbered)) + 1, len(renumbered)]
        old_spans = self._video_spans()
        rows, ep_stats, kept_spans = [], [], []
        for index, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            spans = old_spans.get(int(old_index[lo]), {})
            kept_spans.append(spans)
            ep_stats.append(stats.episode_stats({name: values[lo:hi] for name, values in columns.items()})
                            | {key: span[3] for key, span in spans.items()})
            rows.append(self._episode_row(index, int(hi - lo), chunk, file, int(lo), ep_stats[-1], spans))
        # video files no kept episode plays from go with the dropped episodes
        unused = [layout.video_path(key, number) for key in self.video_keys
                  for number in layout.video_numbers(self.root, key)
                  if all(spans[key][0] != number for spans in kept_spans)]
        dropped = set(drop)
        entries = [entry for entry in self.episodes_meta if entry["episode_index"] not in dropped]
        meta = dict(self.meta, episodes=[{**entry, "episode_index": i} for i, entry in enumerate(entries)])
        sidecar.validate_sidecar(meta)
        info = dict(self.info, total_episodes=len(rows), total_frames=len(renumbered),
                    splits={"train": f"0:{len(rows)}"})
        new_stats = stats.aggregate(ep_stats)

        episodes_table = _episodes_table(rows)
        self._commit_files(number, data, episodes_table, new_stats, meta, info,
                           replaced=[other for other in numbers if other != number], dropped_videos=unused)
        self._written, self._next_number = [(number, data, episodes_table)], None

    def _commit_files(self, number: int, data: pa.Table, episodes: pa.Table, new_stats: dict, meta: dict,
                      info: dict, replaced: Sequence[int] = (), videos: Sequence[tuple[Path, Path, bool]] = (),
                      dropped_videos: Sequence[Path] = ()) -> None:
        """One commit of data and episodes file ``number`` with the statistics, sidecar and
        info.json that describe the dataset after it; files ``replaced`` are deleted in it,
        ``videos`` ((final path, source, move or copy)) added, ``dropped_videos`` deleted."""
        tx = Transaction(self.root)
        try:
            write_data_file(data, tx.stage_path(layout.data_path(number)))
            _write_episodes_file(episodes, tx.stage_path(layout.episodes_path(number)))
            for other in replaced:
                tx.stage_delete(layout.data_path(other))
                tx.stage_delete(layout.episodes_path(other))
            for final, source, move in videos:
                (shutil.move if move else shutil.copyfile)(source, tx.stage_path(final))
            for final in dropped_videos:
                tx.stage_delete(final)
            tx.stage_bytes(layout.STATS, dumps_json(stats.to_json(new_stats), indent=None))
            tx.stage_bytes(layout.SIDECAR, dumps_json(meta, indent=None))
            tx.stage_bytes(layout.INFO, dumps_json(info))
        except BaseException:
            tx.abort()
            raise
        tx.commit()
        self.info, self.meta, self._stats = info, meta, new_stats

    def _check_episode(self, ep: Episode) -> None:
        s, a = len(self.state_names), len(self.action_names)
        t = len(ep.mode)
        problems = []
        if t == 0:
            problems.append("it has no steps")
        for name, arr, width in (("state", ep.state, s), ("action", ep.action, a), ("disturbance", ep.disturbance, a)):
            if arr.shape != (t, width):
                problems.append(f"{name} has shape {arr.shape}, expected ({t}, {width})")
            elif not np.all(np.isfinite(arr)):
                problems.append(f"{name} has NaN or infinite values")
        valid = {m["id"] for m in self.modes}
        bad = sorted(set(np.unique(ep.mode).tolist()) - valid)
        if bad:
            problems.append(f"modes {bad} are not in the mode table {sorted(valid)}")
        elif ep.disturbance.shape == (t, a):
            auto = ~np.isin(ep.mode, self.manual_modes)
            if np.any(ep.disturbance[auto] != 0):
                problems.append("disturbance is non-zero on automatic steps")
        problems += self._takeover_problems(ep, t, a, valid)
        if ep.iteration < 1:
            problems.append(f"iteration {ep.iteration} is not ≥ 1")
        keys = set(self.video_keys)
        for what, given in (("frames", ep.images), ("streams", ep.videos)):
            if given and set(given) != keys:
                problems.append(f"camera {what} {sorted(given)} are not the dataset's cameras {sorted(keys)}")
        if keys and not (set(ep.images) == keys or set(ep.videos) == keys):
            problems.append(f"it has no frames of the dataset's cameras {sorted(keys)}")
        for key, frames in ep.images.items():
            if key in keys and (frames.dtype != np.uint8 or frames.shape != (t, *self.camera_shape(key))):
                problems.append(f"{key} frames are {frames.dtype} {frames.shape}, expected uint8 "
                                f"{(t, *self.camera_shape(key))}")
        if problems:
            raise DatasetError("episode refused, nothing written: " + "; ".join(problems))

    def _takeover_problems(self, ep: Episode, t: int, a: int, modes: set[int]) -> list[str]:
        """A takeover episode's arrays: their shapes, the operator's modes, and on intervention
        steps the operator's intent equal to what ran; elsewhere no disturbance. A dataset
        without the takeover features takes only episodes the operator acted on throughout."""
        if ep.intervention is None:
            return []
        if not self.has_takeover and not ep.intervention.all():
            return ["it has steps a learned system acted on, and this dataset has no intervention feature"]
        problems = []
        if ep.intervention.shape != (t,) or ep.operator_mode.shape != (t,):
            return [f"intervention and operator mode must have {t} steps"]
        if ep.operator_action.shape != (t, a) or not np.all(np.isfinite(ep.operator_action)):
            return [f"the operator's action must be ({t}, {a}) finite values"]
        if not set(np.unique(ep.operator_mode).tolist()) <= modes:
            problems.append("operator modes are not in the mode table")
        acted = ep.intervention
        if np.any(ep.operator_mode[acted] != ep.mode[acted]) or np.any(ep.operator_action[acted] != ep.action[acted]):
            problems.append("on intervention steps the operator's mode and action must be the recorded ones")
        if np.any(ep.disturbance[~acted] != 0):
            problems.append("disturbance is non-zero on steps the learned system acted on")
        return problems

    def _takeover_columns(self, ep: Episode) -> dict[str, np.ndarray]:
        if not self.has_takeover:
            return {}
        if ep.intervention is None:  # demonstrated: the operator acted on every step
            return {layout.INTERVENTION: np.ones(len(ep), bool), layout.OPERATOR_MODE: ep.mode,
                    layout.OPERATOR_ACTION: ep.action}
        return {layout.INTERVENTION: ep.intervention, layout.OPERATOR_MODE: ep.operator_mode,
                layout.OPERATOR_ACTION: ep.operator_action}

    def _frame_columns(self, ep: Episode, episode_index: int, first_frame: int) -> dict[str, np.ndarray]:
        """Every per-frame column of one episode, in ``info.json``'s feature order."""
        t = len(ep)
        frame_index = np.arange(t, dtype=np.int64)
        robot, environment = state_split(self.state_names, self.environment_state_names)
        states = {layout.STATE: ep.state[:, robot]}
        if len(environment):
            states[layout.ENVIRONMENT_STATE] = ep.state[:, environment]
        return {
            **states, layout.ACTION: ep.action, layout.DISTURBANCE: ep.disturbance,
            layout.MODE: ep.mode, layout.ITERATION: np.full(t, ep.iteration, np.int64),
            **self._takeover_columns(ep),
            "timestamp": (frame_index / self.fps).astype(np.float32), "frame_index": frame_index,
            "episode_index": np.full(t, episode_index, np.int64), "index": first_frame + frame_index,
            "task_index": np.zeros(t, np.int64),
        }

    @staticmethod
    def _frames_table(columns: dict[str, np.ndarray]) -> pa.Table:
        return pa.table({name: _vector_column(values, pa.float32()) if values.ndim == 2 else pa.array(values)
                         for name, values in columns.items()})

    def _episode_row(self, index, length, chunk, file, first_frame, ep_stats, spans=None) -> dict:
        row = {"episode_index": index, "tasks": [self.task_string()], "length": length,
               "data/chunk_index": chunk, "data/file_index": file,
               "dataset_from_index": first_frame, "dataset_to_index": first_frame + length}
        for key, (number, lo, hi, _) in (spans or {}).items():
            video_chunk, video_file = layout.chunk_and_file(number)
            row |= {f"videos/{key}/chunk_index": video_chunk, f"videos/{key}/file_index": video_file,
                    f"videos/{key}/from_timestamp": float(lo), f"videos/{key}/to_timestamp": float(hi)}
        for feature, values in ep_stats.items():
            for name, v in values.items():
                row[f"stats/{feature}/{name}"] = np.asarray(v)
        row["meta/episodes/chunk_index"] = chunk
        row["meta/episodes/file_index"] = file
        return row

    def sidecar_entry(self, ep: Episode, index: int) -> dict:
        """The ``meta/dipa.json`` entry of ``ep`` as episode ``index``, recorded here and now."""
        return {
            "episode_index": index, "iteration": int(ep.iteration), "length": len(ep),
            "operator": {"kind": ep.operator_kind, "id": ep.operator_id},
            "seed": None if ep.seed is None else int(ep.seed), "success": bool(ep.success),
            "manual_steps": ep.manual_steps(self.manual_modes), "mode_switches": ep.mode_switches,
            "duration_s": None if ep.duration_s is None else round(float(ep.duration_s), 6),
            "host": socket.gethostname(), "created": utc_now(),
            **({"takeover": self._takeover_entry(ep)} if ep.takeover is not None else {}),
        }

    def _takeover_entry(self, ep: Episode) -> dict:
        """The operator's burden in a takeover episode and how it was gated."""
        acted = ep.operator_steps
        return {"steps": int(acted.sum()), "manual_steps": int((acted & np.isin(ep.mode, self.manual_modes)).sum()),
                **ep.takeover}

    def task_string(self) -> str:
        """LeRobot's task string (``meta/tasks.parquet``)."""
        if not hasattr(self, "_task_str"):
            column = read_parquet(self.root / layout.TASKS, columns=["task"]).column("task")
            if len(column) == 0 or not pa.types.is_string(column.type):
                raise DatasetError(f"{self.root / layout.TASKS} holds no task string; run `dipa dataset validate`")
            self._task_str = column[0].as_py()
        return self._task_str

    def _scan_next_file_number(self) -> int:
        numbers = [layout.numbered_file(p) for folder in (layout.DATA_DIR, layout.EPISODES_DIR)
                   for p in layout.parquet_files(self.root, folder)]
        return max(numbers, default=-1) + 1

    def _load_stats(self) -> dict | None:
        path = self.root / layout.STATS
        if not path.exists():
            return None
        try:
            return stats.from_json(paths.read_json(path))
        except ValueError as err:
            raise DatasetError(f"{path} is not LeRobot feature statistics ({err}); "
                               f"run `dipa dataset validate --dataset {self.root}`") from None

    # -- reading ----------------------------------------------------------------------

    def iter_episodes(self, iterations: Sequence[int] | None = None) -> Iterator[Episode]:
        """Episodes as numpy arrays, in episode order, optionally only some iterations.

        Raises ``DatasetError`` for columns of the wrong type or width and for NaN or infinite
        values: nothing downstream (training, Σ, export) ever sees them. A read-only dataset is
        read as of one commit (``storage.reading``)."""
        by_index = {e["episode_index"]: e for e in self.episodes_meta}
        wanted = None if iterations is None else set(int(k) for k in iterations)
        robot, environment = state_split(self.state_names, self.environment_state_names)
        widths = {layout.STATE: len(robot), layout.ACTION: len(self.action_names),
                  layout.DISTURBANCE: len(self.action_names), layout.MODE: None, layout.ITERATION: None,
                  "episode_index": None}
        if len(environment):
            widths[layout.ENVIRONMENT_STATE] = len(environment)
        takeover = self.has_takeover
        if takeover:
            widths |= {layout.OPERATOR_MODE: None, layout.OPERATOR_ACTION: len(self.action_names)}
        read = list(widths) + ([layout.INTERVENTION] if takeover else [])
        with contextlib.nullcontext() if self._lock else reading(self.root):
            segments = self.video_segments()
            for path in layout.parquet_files(self.root, layout.DATA_DIR):
                table = read_parquet(path, columns=read)
                where = path.relative_to(self.root)
                cols = {k: _checked_column(table.column(k), width, f"{where}: {k}") for k, width in widths.items()}
                state = np.empty((len(cols[layout.STATE]), len(self.state_names)), np.float32)
                state[:, robot] = cols[layout.STATE]
                if len(environment):
                    state[:, environment] = cols[layout.ENVIRONMENT_STATE]
                if takeover:
                    cols[layout.INTERVENTION] = _checked_flags(table.column(layout.INTERVENTION),
                                                               f"{where}: {layout.INTERVENTION}")
                ep_index, iteration = cols["episode_index"], cols[layout.ITERATION]
                bounds = np.flatnonzero(np.diff(ep_index)) + 1
                for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ep_index)]):
                    if wanted is not None and int(iteration[lo]) not in wanted:
                        continue
                    meta = by_index.get(int(ep_index[lo]), {})
                    operator = meta.get("operator", {"kind": "imported", "id": "unknown"})
                    yield Episode(
                        state=state[lo:hi], action=cols[layout.ACTION][lo:hi],
                        disturbance=cols[layout.DISTURBANCE][lo:hi], mode=cols[layout.MODE][lo:hi],
                        iteration=int(iteration[lo]), operator_kind=operator["kind"], operator_id=operator["id"],
                        seed=meta.get("seed"), success=bool(meta.get("success", False)),
                        duration_s=meta.get("duration_s"), index=int(ep_index[lo]),
                        **({"intervention": cols[layout.INTERVENTION][lo:hi],
                            "operator_mode": cols[layout.OPERATOR_MODE][lo:hi],
                            "operator_action": cols[layout.OPERATOR_ACTION][lo:hi]} if takeover else {}),
                        videos=segments.get(int(ep_index[lo]), {}),
                    )

    def episodes(self, iterations: Sequence[int] | None = None) -> list[Episode]:
        return list(self.iter_episodes(iterations))


def read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    """``pq.read_table`` with unreadable or incomplete files, and missing columns, reported as
    a ``DatasetError``."""
    try:
        metadata = pq.read_metadata(path)
        size = _decoded_bytes(metadata)
        if size > limits.MAX_DECODED_BYTES:
            raise DatasetError(f"{path} declares {metadata.num_rows} rows, {size} bytes once decoded (more than "
                               f"the {limits.MAX_DECODED_BYTES} one file may take); it was not read")
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{path} cannot be read: {str(err).splitlines()[0]}") from None


def _decoded_bytes(metadata: pq.FileMetaData) -> int:
    """Memory a parquet file takes once read, from its footer alone: rows × the schema's fixed
    widths, plus the encoded size of variable-width data."""
    def width(typ: pa.DataType) -> int:
        if pa.types.is_fixed_size_list(typ):
            return typ.list_size * width(typ.value_type)
        try:
            return max(1, typ.bit_width // 8)
        except ValueError:  # variable width: counted through the encoded size below
            return 8

    per_row = sum(width(field.type) for field in metadata.schema.to_arrow_schema())
    encoded = sum(metadata.row_group(i).total_byte_size for i in range(metadata.num_row_groups))
    return metadata.num_rows * per_row + encoded


def _checked_column(column: pa.ChunkedArray, width: int | None, where: str) -> np.ndarray:
    """``column_to_numpy`` for a column that must be numeric scalars (``width`` None) or float
    vectors of ``width`` with finite values: fixed-width lists as dipa writes them, or lists
    with every row ``width`` long, as LeRobot's merge writes them."""
    typ = column.type
    if width is None:
        if not pa.types.is_integer(typ):
            raise DatasetError(f"{where} is {typ}, expected integers; run `dipa dataset validate`")
        return column_to_numpy(column, None)
    fixed = pa.types.is_fixed_size_list(typ) and typ.list_size == width
    rows_of_width = (pa.types.is_list(typ) and not column.null_count
                     and (len(column) == 0 or pc.min_max(pc.list_value_length(column)).as_py() == {
                         "min": width, "max": width}))
    if not ((fixed or rows_of_width) and pa.types.is_floating(typ.value_type)):
        raise DatasetError(f"{where} is {typ}, expected {width} floats per step; run `dipa dataset validate`")
    values = column_to_numpy(column, width)
    if not np.all(np.isfinite(values)):
        raise DatasetError(f"{where} has NaN or infinite values; nothing is trained or exported from them")
    return values


def _checked_flags(column: pa.ChunkedArray, where: str) -> np.ndarray:
    """A column that must be booleans without missing values, as numpy."""
    if not pa.types.is_boolean(column.type) or column.null_count:
        raise DatasetError(f"{where} is {column.type}"
                           f"{' with missing values' if column.null_count else ''}, expected booleans; "
                           f"run `dipa dataset validate`")
    return column_to_numpy(column, None).astype(bool)


# pandas' own metadata, so that ``pd.read_parquet`` (LeRobot's ``load_tasks``) restores the
# task string as the index without dipa importing pandas.
_TASKS_PANDAS_METADATA = json.dumps({
    "index_columns": ["task"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                        "metadata": {"encoding": "UTF-8"}}],
    "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None}],
    "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.3.3",
})


def _write_tasks(path: Path, task: str) -> None:
    """``meta/tasks.parquet`` as LeRobot writes it: the task string is the pandas index."""
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task], pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": _TASKS_PANDAS_METADATA}), path)


def write_data_file(table: pa.Table, path: Path) -> None:
    # column statistics only where LeRobot filters (episode_index): the others cost time
    pq.write_table(table, path, write_statistics=["episode_index", "index"], use_dictionary=False)


def _write_episodes_file(table: pa.Table, path: Path) -> None:
    pq.write_table(table, path, write_statistics=False, use_dictionary=False)


def _episodes_table(rows: list[dict]) -> pa.Table:
    """Rows of ``meta/episodes`` with LeRobot's column types (stats as lists of float64)."""
    names = list(rows[0])
    stat_names = [n for n in names if n.startswith("stats/")]
    lists = {}
    for leaf, counts in ((pa.float64(), False), (pa.int64(), True)):
        vectors = [n for n in stat_names if n.endswith("/count") == counts and np.ndim(rows[0][n]) == 1]
        lists |= _list_columns(rows, vectors, leaf)
    columns = {}
    for name in names:
        if name in lists:
            columns[name] = lists[name]
        elif name in stat_names:
            columns[name] = _nested_lists(np.stack([r[name] for r in rows]),
                                          pa.int64() if name.endswith("/count") else pa.float64())
        elif name == "tasks":
            columns[name] = pa.array([r[name] for r in rows], pa.list_(pa.string()))
        else:
            columns[name] = pa.array([r[name] for r in rows],
                                     pa.float64() if name.endswith("_timestamp") else pa.int64())
    return pa.table(columns)


def _list_columns(rows: list[dict], names: list[str], leaf: pa.DataType) -> dict[str, pa.Array]:
    """Columns ``names`` of one list per row (each row's value a vector), as slices of one list
    array: building a list array costs far more than its values, and a commit of one episode
    builds a hundred of them."""
    vectors = [np.asarray(r[name]) for name in names for r in rows]
    sizes = [len(v) for v in vectors]
    if not vectors or sum(sizes) > np.iinfo(np.int32).max:  # list offsets are int32
        return {name: _nested_lists(np.stack([r[name] for r in rows]), leaf) for name in names}
    offsets = np.zeros(len(sizes) + 1, np.int32)
    np.cumsum(sizes, out=offsets[1:])
    every = pa.ListArray.from_arrays(pa.array(offsets), pa.array(np.concatenate(vectors), leaf))
    return {name: every.slice(k * len(rows), len(rows)) for k, name in enumerate(names)}


def _nested_lists(stacked: np.ndarray, leaf: pa.DataType) -> pa.Array:
    """(R, d1, ..., dk) → R rows of k-deep nested lists (a vector's statistics are one list,
    an image's (C, 1, 1) three), built from the numbers without a Python list of each."""
    array = pa.array(stacked.reshape(-1), leaf)
    for width in reversed(stacked.shape[1:]):
        offsets = np.arange(0, len(array) + 1, width, dtype=np.int32)
        array = pa.ListArray.from_arrays(offsets, array)
    return array


def _load_metadata(root: Path) -> tuple[dict, dict]:
    """``meta/info.json`` and ``meta/dipa.json``, checked to be what every accessor assumes."""
    info = paths.read_json(root / layout.INFO)
    meta = sidecar.load_sidecar(root)
    naming = environment_names_problems(meta["state_names"], meta["environment_state_names"])
    if naming:
        raise DatasetError(f"{root / layout.SIDECAR}: {naming[0]}; run `dipa dataset validate --dataset {root}`")
    problems = info_problems(info, meta)
    if problems:
        raise DatasetError(f"{root / layout.INFO}: {problems[0]}; run `dipa dataset validate --dataset {root}`")
    return info, meta


def info_problems(info: dict, meta: dict) -> list[str]:
    """What in ``info.json`` does not fit a dipa dataset described by ``meta`` (types, bounds,
    the vector widths and the episode count)."""
    def count(key: str) -> bool:
        value = info.get(key)
        return type(value) is int and 0 <= value <= limits.MAX_COUNT

    problems = []
    fps = info.get("fps")
    if type(fps) is not int or not 1 <= fps <= limits.MAX_FPS:
        problems.append(f"fps is {fps!r}, expected a whole number from 1 to {limits.MAX_FPS}")
    problems += [f"{key} is {info.get(key)!r}, expected a whole number from 0 to {limits.MAX_COUNT}"
                 for key in ("total_episodes", "total_frames") if not count(key)]
    features = info["features"]
    robot, environment = state_split(meta["state_names"], meta["environment_state_names"])
    widths = {layout.STATE: len(robot), layout.ACTION: len(meta["action_names"]),
              layout.DISTURBANCE: len(meta["action_names"]), layout.MODE: 1, layout.ITERATION: 1}
    if len(environment):
        widths[layout.ENVIRONMENT_STATE] = len(environment)
    for key, width in widths.items():
        feature = features.get(key)
        if not isinstance(feature, dict) or feature.get("shape") != [width]:
            shape = feature.get("shape") if isinstance(feature, dict) else feature
            problems.append(f"feature {key} has shape {shape!r}, expected [{width}] (from meta/dipa.json)")
    problems += _video_feature_problems(features)
    if not problems and info["total_episodes"] != len(meta["episodes"]):
        problems.append(f"total_episodes is {info['total_episodes']} but meta/dipa.json lists "
                        f"{len(meta['episodes'])} episodes")
    return problems


def _video_feature_problems(features: dict) -> list[str]:
    """A video feature must be ``observation.images.<camera>`` of RGB frames of a size dipa writes."""
    problems = []
    for key, feature in features.items():
        if not (isinstance(feature, dict) and feature.get("dtype") == "video"):
            continue
        shape = feature.get("shape")
        if layout.camera_of(key) is None:
            problems.append(f"video feature {key!r} is not observation.images.<camera> (a camera name of letters, "
                            f"digits, '_' and '-')")
        elif not (isinstance(shape, list) and len(shape) == 3 and all(type(v) is int for v in shape)
                  and shape[2] == 3 and limits.MIN_CAMERA_SIDE <= shape[0] <= limits.MAX_CAMERA_HEIGHT
                  and limits.MIN_CAMERA_SIDE <= shape[1] <= limits.MAX_CAMERA_WIDTH):
            problems.append(f"video feature {key} has shape {shape!r}, expected [height, width, 3] within "
                            f"{limits.MAX_CAMERA_WIDTH}×{limits.MAX_CAMERA_HEIGHT}")
    return problems


def _check_files(root: Path, info: dict) -> None:
    """What a writer checks before appending: every data and episodes file has LeRobot's name,
    a partner of the same number, a readable footer, and the rows ``info.json`` counts."""
    rows = {}
    for folder in (layout.DATA_DIR, layout.EPISODES_DIR):
        rows[folder] = {}
        for path in layout.parquet_files(root, folder):
            number = layout.numbered_file(path)
            if number is None:
                raise DatasetError(f"{path} is not a LeRobot file name (chunk-CCC/file-FFF.parquet); "
                                   f"LeRobot would read it as data — move it out of the dataset")
            try:
                rows[folder][number] = pq.read_metadata(path).num_rows
            except (pa.ArrowException, OSError) as err:
                raise DatasetError(f"{path} cannot be read ({str(err).splitlines()[0]}); nothing was written "
                                   f"— restore the file from a copy (`dipa dataset verify`)") from None
    data, episodes = rows[layout.DATA_DIR], rows[layout.EPISODES_DIR]
    if set(data) != set(episodes):
        odd = sorted(set(data) ^ set(episodes))[0]
        raise DatasetError(f"{root}: file number {odd} is in only one of data/ and meta/episodes/; "
                           f"run `dipa dataset validate --dataset {root}`")
    for folder, total, key in ((data, info["total_frames"], "frames"), (episodes, info["total_episodes"], "episodes")):
        if sum(folder.values()) != total:
            raise DatasetError(f"{root}: meta/info.json counts {total} {key}, the files hold {sum(folder.values())}; "
                               f"run `dipa dataset validate --dataset {root}`")


def check_is_dipa_dataset(root: Path) -> None:
    """Raise a one-line ``DatasetError`` saying what ``root`` is when it is not a dipa dataset."""
    if not root.exists():
        raise DatasetError(f"{root} does not exist")
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder")
    links = paths.links_under(root)
    if links:
        raise DatasetError(f"{links[0]} is a symbolic link; a dataset may not hold links "
                           f"(copy the files in instead){f' ({len(links) - 1} more)' if len(links) > 1 else ''}")
    info_path = root / layout.INFO
    if not info_path.exists():
        if (root / "meta" / "info.json").exists() or (root / "meta").exists():
            raise DatasetError(f"{root} has no meta/info.json: not a LeRobot dataset")
        raise DatasetError(f"{root} is not a dataset (no meta/info.json)")
    info = paths.read_json(info_path)
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version != layout.CODEBASE_VERSION:
        raise DatasetError(f"{root} is a LeRobot {version or 'unknown-version'} dataset; dipa reads "
                           f"{layout.CODEBASE_VERSION} (convert it with lerobot's v30 converter first)")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(f"{info_path} has no features table")
    missing = [k for k in (layout.MODE, layout.ITERATION, layout.DISTURBANCE) if k not in features]
    if missing or not (root / layout.SIDECAR).exists():
        what = f"no {', '.join(missing)} feature{'s' if len(missing) > 1 else ''}" if missing else "no meta/dipa.json"
        raise DatasetError(f"{root} is a plain LeRobot dataset ({what}); "
                           f"bring it in with `dipa dataset import-lerobot {root} --out DIR`")
