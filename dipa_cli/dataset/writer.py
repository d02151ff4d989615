"""Writing a dataset: a new one (``create``), episodes appended with their camera streams
(``DatasetWriter.append_episodes``), compaction, dropping episodes, Σ, workload ratings and
artifacts recorded — each change one atomic commit (``storage.Transaction``) that replaces the
metadata's ``info``/``meta`` when it has landed. An episode passes ``rules`` before anything of
it is written, and a writer opens only a dataset whose files all pass them (``check_files``,
``DatasetReader.check_frames``, which reads again only the files not recorded as checked and
unchanged since: ``checked``)."""

from __future__ import annotations

import shutil
import socket
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dipa_cli import limits
from dipa_cli.dataset import checked, layout, paths, rules, sidecar, stats, video
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.io_utils import (
    column_to_numpy,
    episodes_table,
    read_parquet,
    vector_column,
    write_data_file,
    write_episodes_file,
    write_tasks,
)
from dipa_cli.dataset.layout import dipa_features, state_split
from dipa_cli.dataset.metadata import DatasetMetadata, DatasetSpec, utc_now, with_cameras
from dipa_cli.dataset.reader import DatasetReader
from dipa_cli.dataset.storage import Transaction, WriterLock, dumps_json, roll_forward
from dipa_cli.errors import DatasetError


def create(root: str | Path, spec: DatasetSpec, *, task_string: str | None = None,
       sigma_history: list[dict] | None = None,
       cameras: dict[str, tuple[int, int]] | None = None) -> tuple[dict, dict, WriterLock]:
    """A new, empty dataset; ``sigma_history`` replaces the initial Σ_1 = 0 (a merge keeps its sources');
    ``cameras`` (name → (height, width)) adds a video feature ``observation.images.<name>`` each."""
    root = Path(root)
    cameras = cameras or {}
    for name, (height, width) in cameras.items():
        if layout.camera_of(layout.video_key(name)) is None:
            raise DatasetError(f"camera name {name!r} is not letters, digits, '_' and '-'")
        video.check_frame_size(width, height)
    _check_new_folder(root)
    if spec.fps <= 0:
        raise DatasetError(f"fps must be positive, got {spec.fps}")
    meta = sidecar.new_sidecar(spec)
    if sigma_history is not None:
        meta["sigma_history"] = sigma_history
    sidecar.validate_sidecar(meta)
    info = {
        "codebase_version": layout.CODEBASE_VERSION,
        "robot_type": spec.robot_type,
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
    lock.acquire()  # another process creating the same dataset holds it: refused, naming that process
    try:
        roll_forward(root)  # what a killed creation left
        _check_new_folder(root)  # another creation may have ended between the check above and the lock
        with Transaction(root) as tx:
            write_tasks(tx.stage_path(layout.TASKS), task_string or spec.task_name)
            tx.stage_bytes(layout.SIDECAR, dumps_json(meta))
            tx.stage_bytes(layout.INFO, dumps_json(info))  # info.json last: it marks a dataset
            tx.commit()
    except BaseException:
        lock.release()
        raise
    return info, meta, lock


def _check_new_folder(root: Path) -> None:
    """Refuse a folder that holds a dataset or anything but what a creation holds before its commit
    lands (the writer lock, temporaries, a journal): a creation killed before its end, or under way."""
    if not root.exists():
        return
    meta = root / "meta"
    leftovers = ({"meta"} >= {p.name for p in root.iterdir()} and not (root / layout.INFO).exists()
                 and (not meta.exists() or (meta.is_dir() and not meta.is_symlink() and all(
                     p.name in (layout.LOCK.name, layout.JOURNAL.name) or layout.TMP_MARK in p.name
                     for p in meta.iterdir()))))
    if not leftovers:
        raise DatasetError(f"{root} already exists and is not empty; open it or choose another folder")


class DatasetWriter:
    """Appends to and changes the dataset that ``ds`` describes, holding its writer ``lock``
    (released by ``close``); ``reader`` reads what is there already."""

    def __init__(self, ds: DatasetMetadata, reader: DatasetReader, lock: WriterLock):
        self.ds = ds
        self.reader = reader
        self.lock = lock
        self._written: list[tuple[int, pa.Table, pa.Table]] = []  # (file number, data, episodes) this session
        # the writer holds the lock, so nobody else changes these between its appends
        self._next_number: int | None = None
        self._next_video_number: dict[str, int] = {}
        self._stats: dict | None = None
        self.checked_files: dict[str, dict] = {}
        """The record of checked files (``checked``) as it stands: the entries of the data files
        checked when the dataset was opened and of those committed since, saved by ``close``."""
        self._checked_changed = False

    def close(self) -> None:
        if self._checked_changed:  # once per writer, not per commit: saving may wait for the clock's next tick
            checked.save(self.ds.root, self.checked_files)
        self.lock.release()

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
        if not episodes:
            return []
        if provenance is not None and len(provenance) != len(episodes):
            raise DatasetError(f"{len(provenance)} provenance entries for {len(episodes)} episodes")
        frame_rules = rules.FrameRules.of(self.ds)
        for i, ep in enumerate(episodes):
            self._check_episode(ep, self.ds.num_episodes + i, frame_rules)
        if self._next_number is None:
            self._next_number = self._scan_next_file_number()
        if not self.ds.video_keys:
            return self._append(episodes, provenance, self._next_number, None)
        with video.scratch_folder() as scratch:
            return self._append(episodes, provenance, self._next_number, Path(scratch))

    def _append(self, episodes: Sequence[Episode], provenance: Sequence[dict] | None, number: int,
                scratch: Path | None) -> list[int]:
        first_episode, first_frame = self.ds.num_episodes, self.ds.num_frames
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
            entries.append(sidecar_entry(self.ds, ep, index) if provenance is None
                           else {**provenance[i], "episode_index": index})
            tables.append(table)
            frame += len(ep)

        info = dict(self.ds.info, total_episodes=first_episode + len(episodes), total_frames=frame,
                    splits={"train": f"0:{first_episode + len(episodes)}"}, features=features)
        meta = dict(self.ds.meta, episodes=self.ds.meta["episodes"] + entries)
        new_stats = stats.aggregate(([self._stats] if self._stats else []) + ep_stats)

        data_table, episodes_rows = pa.concat_tables(tables), episodes_table(rows)
        self._commit_files(number, data_table, episodes_rows, new_stats, meta, info, videos=video_files)
        self._next_number = number + 1
        self._written.append((number, data_table, episodes_rows))
        return list(range(first_episode, first_episode + len(episodes)))

    def _stage_videos(self, episodes: Sequence[Episode], scratch: Path | None):
        """The camera streams of ``episodes`` as files to commit: frames (``Episode.images``) are
        encoded into one new file per camera, streams already encoded (``Episode.videos``, a
        merge) are copied file by file. Returns each episode's spans (key → (file number, from,
        to, stats)), the files ((final path, source, whether to move it)) and the features with
        every video feature's ``info``."""
        spans: list[dict] = [{} for _ in episodes]
        files: list[tuple[Path, Path, bool]] = []
        features = self.ds.info["features"]
        for key in self.ds.video_keys:
            if key not in self._next_video_number:
                self._next_video_number[key] = max(layout.video_numbers(self.ds.root, key), default=-1) + 1
            if all(key in ep.images for ep in episodes):
                number = self._next_video_number[key]
                self._next_video_number[key] += 1
                path, block_stats = video.encode([ep.images[key] for ep in episodes], self.ds.fps, scratch,
                                                 self.ds.camera_codec or video.DEFAULT_CODEC)
                offset = 0
                for i, ep in enumerate(episodes):
                    spans[i][key] = (number, offset / self.ds.fps, (offset + len(ep)) / self.ds.fps, block_stats[i])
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

    def set_sigma(self, iteration: int, sigma, *, full_covariance: bool, provenance: dict) -> None:
        """Record Σ_k (replacing an earlier estimate for the same k)."""
        sigma = np.asarray(sigma, np.float64)
        if not np.all(np.isfinite(sigma)):
            raise DatasetError("Σ has non-finite entries; nothing recorded")
        a = len(self.ds.action_names)
        if sigma.shape != ((a, a) if full_covariance else (a,)):
            raise DatasetError(f"Σ has shape {sigma.shape}, expected {(a, a) if full_covariance else (a,)}")
        last = max((e["iteration"] for e in self.ds.sigma_history), default=0)
        if iteration > last + 1:
            raise DatasetError(f"Σ_{iteration} cannot be recorded before Σ_{last + 1}")
        entry = {"iteration": iteration, "sigma": sigma.tolist(), "full_covariance": full_covariance,
                 "provenance": {"created": utc_now(), "host": socket.gethostname(), **provenance}}
        history = [e for e in self.ds.sigma_history if e["iteration"] != iteration] + [entry]
        history.sort(key=lambda e: e["iteration"])
        meta = dict(self.ds.meta, sigma_history=history)
        self._commit_sidecar(meta)

    def _commit_sidecar(self, meta: dict) -> None:
        """``meta`` as ``meta/dipa.json``, checked, in one commit."""
        sidecar.validate_sidecar(meta)
        with Transaction(self.ds.root) as tx:
            tx.stage_bytes(layout.SIDECAR, dumps_json(meta))
            tx.commit()
        self.ds.meta = meta

    def record_method(self, method: str) -> None:
        """Record ``method`` in ``meta/dipa.json`` of a dataset that records none, in one commit."""
        if self.ds.method is not None:
            raise DatasetError(f"{self.ds.root} records method {self.ds.method} already")
        meta = dict(self.ds.meta, method=method)
        self._commit_sidecar(meta)

    def record_workload(self, entries: Sequence[dict]) -> None:
        """Add ``workload`` entries (``tlx.workload_entry``) to ``meta/dipa.json`` in one commit."""
        meta = dict(self.ds.meta, workload=self.ds.workload + [dict(e) for e in entries])
        self._commit_sidecar(meta)

    def forget_artifacts(self, folder: Path) -> None:
        """Drop the content manifest's entries of the files under ``folder`` (in ``dipa/``), in one
        commit, before the folder is replaced outside a commit: a process killed while replacing it
        leaves files ``verify`` notes as unlisted, not files it calls altered."""
        with Transaction(self.ds.root) as tx:
            tx.forget(Path(folder).relative_to(self.ds.root))
            tx.commit()

    def record_artifacts(self, folder: Path) -> None:
        """List the files now under ``folder`` (in ``dipa/``, written outside commits, e.g. by
        training) in the content manifest, in one commit."""
        with Transaction(self.ds.root) as tx:
            tx.record(Path(folder).relative_to(self.ds.root))
            tx.commit()

    def compact(self) -> None:
        """Merge the files this writer appended into one data and one episodes file, as
        LeRobot's own writer leaves them; one atomic commit. Collection calls it at the end.
        When the dataset would still hold more than ``limits.MAX_LOOSE_FILES`` data files (left
        by collections that were killed before their end), every file is merged."""
        if len(self._written) > 1:
            self._merge(self._written)
        if len(layout.parquet_files(self.ds.root, layout.DATA_DIR)) > limits.MAX_LOOSE_FILES:
            self.compact_all()

    def compact_all(self) -> int:
        """Merge every data and episodes file of the dataset into one of each (for folders
        left with many files, e.g. by interrupted collections); returns the former file count."""
        data_files = layout.parquet_files(self.ds.root, layout.DATA_DIR)
        episode_files = {p.relative_to(self.ds.root / layout.EPISODES_DIR): p
                         for p in layout.parquet_files(self.ds.root, layout.EPISODES_DIR)}
        files = []
        for path in data_files:
            rel = path.relative_to(self.ds.root / layout.DATA_DIR)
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
        with Transaction(self.ds.root) as tx:
            write_data_file(data, tx.stage_path(layout.data_path(number)))
            write_episodes_file(episodes, tx.stage_path(layout.episodes_path(number)))
            for other, _, _ in files[1:]:
                tx.stage_delete(layout.data_path(other))
                tx.stage_delete(layout.episodes_path(other))
            tx.commit()
        self._record_checked(number, data, deleted=[other for other, _, _ in files[1:]])
        self._written = [(number, data, episodes)]

    def drop_episodes(self, episode_ids: Sequence[int]) -> None:
        """Remove episodes in one atomic commit: the remaining ones keep their order and data
        and are renumbered as LeRobot expects (``episode_index`` 0..N-1, ``index`` and
        ``dataset_from/to_index`` contiguous), in one data and one episodes file; their
        ``meta/dipa.json`` entries, ``info.json`` totals and the statistics follow.
        Unknown ids, or all of them, are refused before anything is written."""
        drop = sorted(set(int(i) for i in episode_ids))
        unknown = [i for i in drop if not 0 <= i < self.ds.num_episodes]
        if unknown:
            raise DatasetError(f"{self.ds.root} has episodes 0..{self.ds.num_episodes - 1}; no episode "
                               f"{', '.join(map(str, unknown))}; nothing was dropped")
        if len(drop) == self.ds.num_episodes:
            raise DatasetError(f"dropping every episode of {self.ds.root} would leave an empty dataset; "
                               f"nothing was dropped")
        if not drop:
            return
        files = layout.parquet_files(self.ds.root, layout.DATA_DIR)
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
                  for name, feature in self.ds.info["features"].items()}
        columns = {name: column_to_numpy(data.column(name), widths[name]) for name in data.column_names}
        bounds = np.r_[0, np.flatnonzero(np.diff(renumbered)) + 1, len(renumbered)]
        old_spans = self.reader.video_spans()
        rows, ep_stats, kept_spans = [], [], []
        for index, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            spans = old_spans.get(int(old_index[lo]), {})
            kept_spans.append(spans)
            ep_stats.append(stats.episode_stats({name: values[lo:hi] for name, values in columns.items()})
                            | {key: span[3] for key, span in spans.items()})
            rows.append(self._episode_row(index, int(hi - lo), chunk, file, int(lo), ep_stats[-1], spans))
        # video files no kept episode plays from go with the dropped episodes
        unused = [layout.video_path(key, number) for key in self.ds.video_keys
                  for number in layout.video_numbers(self.ds.root, key)
                  if all(spans[key][0] != number for spans in kept_spans)]
        dropped = set(drop)
        entries = [entry for entry in self.ds.episodes_meta if entry["episode_index"] not in dropped]
        meta = dict(self.ds.meta, episodes=[{**entry, "episode_index": i} for i, entry in enumerate(entries)])
        sidecar.validate_sidecar(meta)
        info = dict(self.ds.info, total_episodes=len(rows), total_frames=len(renumbered),
                    splits={"train": f"0:{len(rows)}"})
        new_stats = stats.aggregate(ep_stats)

        episodes_rows = episodes_table(rows)
        self._commit_files(number, data, episodes_rows, new_stats, meta, info,
                           replaced=[other for other in numbers if other != number], dropped_videos=unused)
        self._written, self._next_number = [(number, data, episodes_rows)], None

    def _commit_files(self, number: int, data: pa.Table, episodes: pa.Table, new_stats: dict, meta: dict,
                      info: dict, replaced: Sequence[int] = (), videos: Sequence[tuple[Path, Path, bool]] = (),
                      dropped_videos: Sequence[Path] = ()) -> None:
        """One commit of data and episodes file ``number`` with the statistics, sidecar and
        info.json that describe the dataset after it; files ``replaced`` are deleted in it,
        ``videos`` ((final path, source, move or copy)) added, ``dropped_videos`` deleted."""
        with Transaction(self.ds.root) as tx:
            write_data_file(data, tx.stage_path(layout.data_path(number)))
            write_episodes_file(episodes, tx.stage_path(layout.episodes_path(number)))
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
            tx.commit()
        self.ds.info, self.ds.meta, self._stats = info, meta, new_stats
        self._record_checked(number, data, deleted=replaced)

    def _record_checked(self, number: int, data: pa.Table, deleted: Sequence[int]) -> None:
        """Add data file ``number``, just committed from checked episodes, to the record of
        checked files (``checked``), without the files ``deleted`` in the same commit."""
        gone = {layout.data_path(other).as_posix() for other in deleted}
        rel = layout.data_path(number).as_posix()
        self.checked_files = {path: e for path, e in self.checked_files.items() if path not in gone}
        self.checked_files[rel] = checked.entry(checked.fingerprint(self.ds.root / rel),
                                                checked.rules_digest(rules.FrameRules.of(self.ds)),
                                                data.column("episode_index").to_numpy(),
                                                data.column(layout.ITERATION).to_numpy())
        self._checked_changed = True

    def _check_episode(self, ep: Episode, index: int, frame_rules: rules.FrameRules) -> None:
        """Refuse ``ep`` as episode ``index``, nothing written, unless its arrays have the
        dataset's shapes and its frames pass every rule (``rules``)."""
        ds = self.ds
        s, a = len(ds.state_names), len(ds.action_names)
        t = len(ep.mode)
        problems = [] if t else ["it has no steps"]
        for name, arr, width in (("state", ep.state, s), ("action", ep.action, a), ("disturbance", ep.disturbance, a)):
            if arr.shape != (t, width):
                problems.append(f"{name} has shape {arr.shape}, expected ({t}, {width})")
        problems += self._takeover_shape_problems(ep, t, a)
        problems += rules.provenance_problems(operator_kind=ep.operator_kind, operator_id=ep.operator_id)
        if not problems:
            cols = self._frame_columns(ep, index, 0)
            frame_rules = replace(frame_rules, num_episodes=index + 1, iterations={index: ep.iteration})
            problems = [p.removeprefix("episode: ") for p in (rules.frame_problems(cols, frame_rules, "episode")
                                                              + rules.episode_problems(cols, frame_rules, "episode"))]
        keys = set(ds.video_keys)
        for what, given in (("frames", ep.images), ("streams", ep.videos)):
            if given and set(given) != keys:
                problems.append(f"camera {what} {sorted(given)} are not the dataset's cameras {sorted(keys)}")
        if keys and not (set(ep.images) == keys or set(ep.videos) == keys):
            problems.append(f"it has no frames of the dataset's cameras {sorted(keys)}")
        for key, frames in ep.images.items():
            if key in keys and (frames.dtype != np.uint8 or frames.shape != (t, *ds.camera_shape(key))):
                problems.append(f"{key} frames are {frames.dtype} {frames.shape}, expected uint8 "
                                f"{(t, *ds.camera_shape(key))}")
        if problems:
            raise DatasetError("episode refused, nothing written: " + "; ".join(problems))

    def _takeover_shape_problems(self, ep: Episode, t: int, a: int) -> list[str]:
        """A takeover episode's arrays must have the episode's steps; a dataset without the
        takeover features takes only episodes the operator acted on throughout."""
        if ep.intervention is None:
            return []
        if not self.ds.has_takeover and not ep.intervention.all():
            return ["it has steps a learned system acted on, and this dataset has no intervention feature"]
        if ep.intervention.shape != (t,) or ep.operator_mode.shape != (t,) or ep.operator_action.shape != (t, a):
            return [f"intervention and operator mode must have {t} steps, the operator's action ({t}, {a})"]
        return []

    def _takeover_columns(self, ep: Episode) -> dict[str, np.ndarray]:
        if not self.ds.has_takeover:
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
        robot, environment = state_split(self.ds.state_names, self.ds.environment_state_names)
        states = {layout.STATE: ep.state[:, robot]}
        if len(environment):
            states[layout.ENVIRONMENT_STATE] = ep.state[:, environment]
        return {
            **states, layout.ACTION: ep.action, layout.DISTURBANCE: ep.disturbance,
            layout.MODE: ep.mode, layout.ITERATION: np.full(t, ep.iteration, np.int64),
            **self._takeover_columns(ep),
            "timestamp": (frame_index / self.ds.fps).astype(np.float32), "frame_index": frame_index,
            "episode_index": np.full(t, episode_index, np.int64), "index": first_frame + frame_index,
            "task_index": np.zeros(t, np.int64),
        }

    @staticmethod
    def _frames_table(columns: dict[str, np.ndarray]) -> pa.Table:
        return pa.table({name: vector_column(values, pa.float32()) if values.ndim == 2 else pa.array(values)
                         for name, values in columns.items()})

    def _episode_row(self, index, length, chunk, file, first_frame, ep_stats, spans=None) -> dict:
        row = {"episode_index": index, "tasks": [self.ds.task_string()], "length": length,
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

    def _scan_next_file_number(self) -> int:
        numbers = [layout.numbered_file(p) for folder in (layout.DATA_DIR, layout.EPISODES_DIR)
                   for p in layout.parquet_files(self.ds.root, folder)]
        return max(numbers, default=-1) + 1


def check_files(root: Path, info: dict) -> None:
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
                with paths.open_regular(path) as f:
                    rows[folder][number] = pq.read_metadata(f).num_rows
            except (pa.ArrowException, OSError, DatasetError) as err:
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


def sidecar_entry(ds: DatasetMetadata, ep: Episode, index: int) -> dict:
    """The ``meta/dipa.json`` entry of ``ep`` as episode ``index``, recorded here and now."""
    return {
        "episode_index": index, "iteration": int(ep.iteration), "length": len(ep),
        "operator": {"kind": ep.operator_kind, "id": ep.operator_id},
        "seed": None if ep.seed is None else int(ep.seed), "success": bool(ep.success),
        "manual_steps": ep.manual_steps(ds.manual_modes), "mode_switches": ep.mode_switches,
        "duration_s": None if ep.duration_s is None else round(float(ep.duration_s), 6),
        "host": socket.gethostname(), "created": utc_now(),
        **({"takeover": _takeover_entry(ds, ep)} if ep.takeover is not None else {}),
    }


def _takeover_entry(ds: DatasetMetadata, ep: Episode) -> dict:
    """The operator's burden in a takeover episode and how it was gated."""
    acted = ep.operator_steps
    return {"steps": int(acted.sum()), "manual_steps": int((acted & np.isin(ep.mode, ds.manual_modes)).sum()),
            **ep.takeover}
