"""Reading a dataset's frames: episodes as numpy arrays and where their camera streams are.

Every data file is checked against ``rules`` before any of it is used (column dtypes and
widths, finite values, modes of the table, disturbance only on manual steps, who acted,
episode indices and iterations as ``meta/dipa.json`` records them), so nothing downstream —
training, Σ, export, a merge, an append — sees a frame that ``validate`` would reject. Before
an append, a file that ``checked`` shows unchanged since it was checked here is not read again.
"""

from __future__ import annotations

import contextlib
from typing import Iterator, Sequence

import numpy as np

from dipa_cli.dataset import checked, layout, paths, rules, stats, video
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.io_utils import column_to_numpy, read_parquet
from dipa_cli.dataset.layout import state_split
from dipa_cli.dataset.metadata import DatasetMetadata
from dipa_cli.dataset.storage import reading
from dipa_cli.errors import DatasetError


class DatasetReader:
    """The frames of the dataset ``metadata`` describes; ``locked``: the caller holds the writer
    lock, so no commit lands while it reads (otherwise each read is of one commit,
    ``storage.reading``)."""

    def __init__(self, metadata: DatasetMetadata, *, locked: bool, recorded: bool = True):
        self.metadata = metadata
        self.locked = locked
        self.recorded = recorded
        """Whether ``meta/dipa.json`` lists the episodes (not while ``adopt`` rebuilds it)."""

    def _snapshot(self):
        return contextlib.nullcontext() if self.locked else reading(self.metadata.root)

    def data_columns(self) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        """Each data file's dipa columns as numpy (file path relative to the root, key → array),
        after the file passed every frame rule; a rule broken is a one-line ``DatasetError``."""
        frame_rules = rules.FrameRules.of(self.metadata, recorded=self.recorded)
        for path in layout.parquet_files(self.metadata.root, layout.DATA_DIR):
            yield str(path.relative_to(self.metadata.root)), self._checked_columns(path, frame_rules)

    def _checked_columns(self, path, frame_rules: rules.FrameRules) -> dict[str, np.ndarray]:
        ds = self.metadata
        features = {k: f for k, f in frame_rules.features.items()
                    if k not in ("timestamp", "frame_index", "index", "task_index")}
        table = read_parquet(path, columns=list(features))
        where = str(path.relative_to(ds.root))
        problems = rules.column_problems(table, features, where)
        cols = {} if problems else {k: column_to_numpy(table.column(k), frame_rules.width(k)) for k in features}
        if not problems:
            problems = (rules.frame_problems(cols, frame_rules, where)
                        + rules.episode_problems(cols, frame_rules, where))
        if problems:
            raise DatasetError(f"{problems[0]}; nothing is trained, estimated, exported or appended from it "
                               f"— run `dipa dataset validate --dataset {ds.root}`")
        return cols

    def check_frames(self) -> dict[str, dict]:
        """Check every data file, as a writer does before it appends to them, and return each
        one's entry of the record of checked files (``checked``): a file the record shows
        unchanged since it was checked here, under the same rules, is not read again."""
        ds = self.metadata
        frame_rules = rules.FrameRules.of(ds, recorded=self.recorded)
        digest = checked.rules_digest(frame_rules)
        entries = {}
        with self._snapshot():
            known = checked.load(ds.root) if self.recorded else {}
            for path in layout.parquet_files(ds.root, layout.DATA_DIR):
                rel = path.relative_to(ds.root).as_posix()
                if rel in known and checked.still_holds(known[rel], path, digest, frame_rules):
                    entries[rel] = known[rel]
                    continue
                stat = checked.fingerprint(path)
                cols = self._checked_columns(path, frame_rules)
                entries[rel] = checked.entry(stat, digest, cols["episode_index"], cols[layout.ITERATION])
        return entries

    def iter_episodes(self, iterations: Sequence[int] | None = None) -> Iterator[Episode]:
        """Episodes as numpy arrays, in episode order, optionally only some iterations."""
        ds = self.metadata
        by_index = {e["episode_index"]: e for e in ds.episodes_meta}
        wanted = None if iterations is None else set(int(k) for k in iterations)
        robot, environment = state_split(ds.state_names, ds.environment_state_names)
        takeover = ds.has_takeover
        with self._snapshot():
            segments = self.video_segments()
            for _, cols in self.data_columns():
                state = np.empty((len(cols[layout.STATE]), len(ds.state_names)), np.float32)
                state[:, robot] = cols[layout.STATE]
                if len(environment):
                    state[:, environment] = cols[layout.ENVIRONMENT_STATE]
                ep_index, iteration = cols["episode_index"], cols[layout.ITERATION]
                for lo, hi in rules.episode_bounds(ep_index):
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

    def video_spans(self) -> dict[int, dict[str, tuple[int, float, float, dict]]]:
        """Each episode's span in the video files, per camera: (file number, from, to, stats),
        read from ``meta/episodes`` and checked to name a file that LeRobot's layout allows."""
        keys = self.metadata.video_keys
        if not keys:
            return {}
        names = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
        spans: dict[int, dict] = {}
        for path in layout.parquet_files(self.metadata.root, layout.EPISODES_DIR):
            where = path.relative_to(self.metadata.root)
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
                    paths.inside(self.metadata.root, layout.video_path(key, number).as_posix(), "meta/episodes"),
                    lo, hi, ep_stats)
                    for key, (number, lo, hi, ep_stats) in per_key.items()}
                for index, per_key in self.video_spans().items()}

    def episode_frames(self, episode: Episode, key: str) -> np.ndarray:
        """The (T, H, W, 3) uint8 frames of camera ``key`` of an episode read from this dataset."""
        return video.decode(episode.videos[key], len(episode), self.metadata.fps, self.metadata.camera_shape(key),
                            f"episode {episode.index}")
