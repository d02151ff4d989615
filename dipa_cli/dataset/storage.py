"""Atomic multi-file commits and the single-writer lock.

An append changes several files (a data file, an episodes file, info.json, stats.json,
dipa.json). Each is first written completely under a temporary name that LeRobot's globs
ignore; then a journal naming every pending rename and deletion is put in place with one
``os.replace`` — the commit point — and the renames follow. A process killed before the
journal lands leaves only temporary files (discarded on the next open); killed after, the
next open rolls the journal forward. Like SQLite's hot journal, recovery runs on open.
The content manifest (``manifest``) is one more staged file of every commit.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Iterator

from dipa_cli.dataset import layout, manifest
from dipa_cli.errors import DatasetLockedError


def tmp_name(final: Path) -> Path:
    return final.with_name(f"{final.name}{layout.TMP_MARK}{uuid.uuid4().hex[:8]}")


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` in one step (for files outside a multi-file commit)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)


@contextlib.contextmanager
def new_folder(final: Path) -> Iterator[Path]:
    """Build a new folder under a temporary name beside ``final`` and rename it into place
    when the block succeeds: a failed or interrupted build leaves no ``final``."""
    final.parent.mkdir(parents=True, exist_ok=True)
    staging = final.with_name(f".{final.name}{layout.TMP_MARK}{uuid.uuid4().hex[:8]}")
    try:
        yield staging
        os.rename(staging, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def dumps_json(obj, indent: int | None = 2) -> bytes:
    """JSON as written to disk; files rewritten on every append pass ``indent=None``."""
    return (json.dumps(obj, indent=indent, allow_nan=False) + "\n").encode()


class Transaction:
    """Stage new file contents and deletions, then apply them all or none, together with the
    manifest entries of exactly those files."""

    def __init__(self, root: Path):
        self.root = root
        self._renames: list[tuple[str, str]] = []
        self._deletes: list[str] = []
        self._entries: dict[str, dict] = {}  # manifest entries of content staged as bytes
        self._recorded: list[Path] = []

    def stage_path(self, relative: Path) -> Path:
        """A temporary path to write the new content of ``relative`` into."""
        final = self.root / relative
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_name(final)
        self._renames.append((str(tmp.relative_to(self.root)), str(relative)))
        return tmp

    def stage_bytes(self, relative: Path, data: bytes) -> None:
        self.stage_path(relative).write_bytes(data)
        self._entries[str(relative)] = manifest.bytes_entry(data)

    def stage_delete(self, relative: Path) -> None:
        self._deletes.append(str(relative))

    def record(self, folder: Path) -> None:
        """List the files under ``folder`` in the manifest as they are now (they were written
        outside any transaction, e.g. checkpoints); entries of files gone from it are dropped."""
        self._recorded.append(Path(folder))

    def commit(self) -> None:
        try:
            self._stage_manifest()
        except BaseException:
            self.abort()
            raise
        journal = {"renames": self._renames, "deletes": self._deletes}
        write_bytes_atomic(self.root / layout.JOURNAL, dumps_json(journal))
        # no sweep for leftovers here: the writer swept them when it opened the dataset
        _apply(self.root, journal)

    def _stage_manifest(self) -> None:
        files = manifest.load(self.root)
        if files is None:
            files = manifest.scan(self.root)
        for tmp, final in self._renames:
            files[final] = self._entries.get(final) or manifest.file_entry(self.root / tmp)
        for rel in self._deletes:
            files.pop(rel, None)
        for folder in self._recorded:
            prefix = f"{folder.as_posix()}/"
            files = {rel: e for rel, e in files.items() if not rel.startswith(prefix)}
            files |= {rel: manifest.file_entry(self.root / rel)
                      for rel in manifest.files_under(self.root, folder) if manifest.is_covered(rel)}
        self.stage_path(layout.MANIFEST).write_bytes(manifest.encode(files))
        self._renames.insert(0, self._renames.pop())  # first: the last rename (info.json) marks a dataset

    def abort(self) -> None:
        for tmp, _ in self._renames:
            (self.root / tmp).unlink(missing_ok=True)
        self._renames.clear()
        self._deletes.clear()
        self._entries.clear()
        self._recorded.clear()


def _apply(root: Path, journal: dict) -> None:
    """Carry out a landed journal (idempotent), then remove it."""
    for tmp, final in journal["renames"]:
        if (root / tmp).exists():
            os.replace(root / tmp, root / final)
    for rel in journal["deletes"]:
        (root / rel).unlink(missing_ok=True)
    (root / layout.JOURNAL).unlink()


def roll_forward(root: Path) -> None:
    """Finish a committed transaction, then drop leftovers of uncommitted ones."""
    journal_path = root / layout.JOURNAL
    if journal_path.exists():
        _apply(root, json.loads(journal_path.read_text()))
    for leftover in root.glob(f"**/*{layout.TMP_MARK}*"):
        if leftover.is_file() and layout.ARTIFACTS_DIR.name not in leftover.relative_to(root).parts[:1]:
            leftover.unlink()


def needs_recovery(root: Path) -> bool:
    return (root / layout.JOURNAL).exists() or any(
        p for p in (root / "meta").glob(f"**/*{layout.TMP_MARK}*")
    ) or any(p for p in (root / layout.DATA_DIR).glob(f"*/*{layout.TMP_MARK}*"))


class WriterLock:
    """An exclusive, non-blocking ``flock`` on ``meta/.dipa.lock``; released when the
    holder exits, however it exits."""

    def __init__(self, root: Path):
        self.path = root / layout.LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise DatasetLockedError(
                f"{self.path.parent.parent} is being written by {holder}; wait for it to finish"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"process {os.getpid()} on {os.uname().nodename}".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
