"""``DipaDataset``: create, open, append to and read a dipa dataset (see ``layout``).

The front of the dataset package, composing its parts as LeRobot's ``LeRobotDataset`` does:

- ``metadata`` — the layout (``DatasetSpec``), ``meta/info.json`` and ``meta/dipa.json``
  checked on open, their accessors and the Σ history (``DatasetMetadata``, which this class is);
- ``reader`` — the frames as episodes, each data file checked against ``rules`` first;
- ``writer`` — appends, camera streams, compaction, dropping episodes, Σ and other records,
  each one atomic commit; present only when opened with ``write=True`` or made by ``create``;
- ``rules`` — what the frames and the mode table must be, shared with ``validate``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from dipa_cli.dataset import manifest, video, writer
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.metadata import DatasetMetadata, DatasetSpec, check_is_dipa_dataset, load_metadata
from dipa_cli.dataset.reader import DatasetReader
from dipa_cli.dataset.storage import WriterLock, reading, roll_forward
from dipa_cli.errors import DatasetError

__all__ = ["DatasetSpec", "DipaDataset", "check_is_dipa_dataset"]


class DipaDataset(DatasetMetadata):
    """A LeRobot v3.0 dataset with DIPA's per-step fields and ``meta/dipa.json``::

        root/
          meta/info.json, stats.json, tasks.parquet, dipa.json, manifest.json
          meta/episodes/chunk-000/file-000.parquet
          data/chunk-000/file-000.parquet
          videos/observation.images.<camera>/chunk-000/file-000.mp4   (with cameras)
          dipa/policies/, dipa/evaluations/                            (written by train, evaluate)

    Open with ``DipaDataset.open(root)`` (read-only) or ``DipaDataset.open(root, write=True)``;
    make a new one with ``DipaDataset.create(root, spec)``. Writers hold an exclusive lock
    until ``close()``; every append is one atomic commit (see ``storage``).
    """

    def __init__(self, root: Path, info: dict, meta: dict, lock: WriterLock | None):
        super().__init__(root, info, meta)
        self.reader = DatasetReader(self, locked=lock is not None)
        self.writer = None if lock is None else writer.DatasetWriter(self, self.reader, lock)

    # -- construction -----------------------------------------------------------------

    @classmethod
    def create(cls, root: str | Path, spec: DatasetSpec, *, task_string: str | None = None,
               sigma_history: list[dict] | None = None,
               cameras: dict[str, tuple[int, int]] | None = None) -> "DipaDataset":
        """A new, empty dataset; ``sigma_history`` replaces the initial Σ_1 = 0 (a merge keeps its sources');
        ``cameras`` (name → (height, width)) adds a video feature ``observation.images.<name>`` each."""
        info, meta, lock = writer.create(root, spec, task_string=task_string, sigma_history=sigma_history,
                                         cameras=cameras)
        return cls(Path(root), info, meta, lock)

    @classmethod
    def open(cls, root: str | Path, *, write: bool = False) -> "DipaDataset":
        """Open for reading, or with ``write`` for appending (the writer lock is taken, an
        interrupted commit finished and leftovers swept). Either way the folder is checked
        first: no links, metadata of the right types and sizes; a writer also checks that
        every data file is present, readable and passes the frame rules (``rules``), reading
        again only the files that ``checked`` does not show unchanged since their check here."""
        root = Path(root)
        check_is_dipa_dataset(root)
        if not write:
            with reading(root):
                info, meta = load_metadata(root)
            return cls(root, info, meta, None)
        lock = WriterLock(root)
        lock.acquire()
        try:
            roll_forward(root)
            manifest.load(root)  # a manifest the commit could not extend is refused before anything is recorded
            info, meta = load_metadata(root)
            writer.check_files(root, info)
            dataset = cls(root, info, meta, lock)
            dataset.writer.checked_files = dataset.reader.check_frames()
            dataset.writer._stats = dataset.load_stats()
            dataset.task_string()
        except BaseException:
            lock.release()
            raise
        return dataset

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def __enter__(self) -> "DipaDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- writing ----------------------------------------------------------------------

    def _writing(self, call: str) -> writer.DatasetWriter:
        if self.writer is None:
            raise DatasetError(f"{self.root} was opened read-only; use DipaDataset.open(root, write=True) to {call}")
        return self.writer

    def append_episode(self, episode: Episode) -> int:
        """Append one episode atomically; returns its episode index."""
        return self._writing("append episodes").append_episode(episode)

    def append_episodes(self, episodes: Sequence[Episode], *, provenance: Sequence[dict] | None = None) -> list[int]:
        """Append episodes in one atomic commit (``DatasetWriter.append_episodes``)."""
        return self._writing("append episodes").append_episodes(episodes, provenance=provenance)

    def set_sigma(self, iteration: int, sigma, *, full_covariance: bool, provenance: dict) -> None:
        """Record Σ_k (replacing an earlier estimate for the same k)."""
        self._writing("record a disturbance level").set_sigma(iteration, sigma, full_covariance=full_covariance,
                                                              provenance=provenance)

    def record_method(self, method: str) -> None:
        """Record the method of a dataset that records none yet (chosen at its first training)."""
        self._writing("record the method").record_method(method)

    def record_workload(self, entries: Sequence[dict]) -> None:
        """Add ``workload`` entries (``tlx.workload_entry``) to ``meta/dipa.json`` in one commit."""
        self._writing("record workload ratings").record_workload(entries)

    def forget_artifacts(self, folder: Path) -> None:
        """See ``DatasetWriter.forget_artifacts``."""
        self._writing("forget artifacts").forget_artifacts(folder)

    def record_artifacts(self, folder: Path) -> None:
        """List the files now under ``folder`` in the content manifest, in one commit."""
        self._writing("record artifacts").record_artifacts(folder)

    def compact(self) -> None:
        """Merge the files this writer appended into one data and one episodes file."""
        self._writing("compact").compact()

    def compact_all(self) -> int:
        """Merge every data and episodes file into one of each; returns the former file count."""
        return self._writing("compact").compact_all()

    def drop_episodes(self, episode_ids: Sequence[int]) -> None:
        """Remove episodes in one atomic commit, the rest renumbered (``DatasetWriter.drop_episodes``)."""
        self._writing("drop episodes").drop_episodes(episode_ids)

    def sidecar_entry(self, ep: Episode, index: int) -> dict:
        """The ``meta/dipa.json`` entry of ``ep`` as episode ``index``, recorded here and now."""
        return writer.sidecar_entry(self, ep, index)

    # -- reading ----------------------------------------------------------------------

    def iter_episodes(self, iterations: Sequence[int] | None = None) -> Iterator[Episode]:
        """Episodes as numpy arrays, in episode order, optionally only some iterations; a data
        file that breaks a rule is a ``DatasetError`` before any of it is used."""
        return self.reader.iter_episodes(iterations)

    def episodes(self, iterations: Sequence[int] | None = None) -> list[Episode]:
        return self.reader.episodes(iterations)

    def video_segments(self) -> dict[int, dict[str, video.VideoSegment]]:
        """Each episode's camera streams: episode index → feature key → where its frames are."""
        return self.reader.video_segments()

    def episode_frames(self, episode: Episode, key: str) -> np.ndarray:
        """The (T, H, W, 3) uint8 frames of camera ``key`` of an episode read from this dataset."""
        return self.reader.episode_frames(episode, key)
