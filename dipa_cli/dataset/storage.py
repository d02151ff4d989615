"""Atomic multi-file commits and the single-writer lock.

An append changes several files (a data file, an episodes file, info.json, stats.json,
dipa.json). Each is first written completely under a temporary name that LeRobot's globs
ignore; then a journal naming every pending rename and deletion is put in place with one
``os.replace`` — the commit point — and the renames follow. A process killed before the
journal lands leaves only temporary files (discarded on the next open); killed after, the
next open rolls the journal forward. Like SQLite's hot journal, recovery runs on open.
"""

from __future__ import annotations

import fcntl
import json
import os
import uuid
from pathlib import Path

from dipa_cli.dataset import layout
from dipa_cli.errors import DatasetLockedError


def tmp_name(final: Path) -> Path:
    return final.with_name(f"{final.name}{layout.TMP_MARK}{uuid.uuid4().hex[:8]}")


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` in one step (for files outside a multi-file commit)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)


def dumps_json(obj, indent: int | None = 2) -> bytes:
    """JSON as written to disk; files rewritten on every append pass ``indent=None``."""
    return (json.dumps(obj, indent=indent, allow_nan=False) + "\n").encode()


class Transaction:
    """Stage new file contents and deletions, then apply them all or none."""

    def __init__(self, root: Path):
        self.root = root
        self._renames: list[tuple[str, str]] = []
        self._deletes: list[str] = []

    def stage_path(self, relative: Path) -> Path:
        """A temporary path to write the new content of ``relative`` into."""
        final = self.root / relative
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_name(final)
        self._renames.append((str(tmp.relative_to(self.root)), str(relative)))
        return tmp

    def stage_bytes(self, relative: Path, data: bytes) -> None:
        self.stage_path(relative).write_bytes(data)

    def stage_delete(self, relative: Path) -> None:
        self._deletes.append(str(relative))

    def commit(self) -> None:
        journal = {"renames": self._renames, "deletes": self._deletes}
        write_bytes_atomic(self.root / layout.JOURNAL, dumps_json(journal))
        roll_forward(self.root)

    def abort(self) -> None:
        for tmp, _ in self._renames:
            (self.root / tmp).unlink(missing_ok=True)
        self._renames.clear()
        self._deletes.clear()


def roll_forward(root: Path) -> None:
    """Finish a committed transaction (idempotent), then drop leftovers of uncommitted ones."""
    journal_path = root / layout.JOURNAL
    if journal_path.exists():
        journal = json.loads(journal_path.read_text())
        for tmp, final in journal["renames"]:
            if (root / tmp).exists():
                os.replace(root / tmp, root / final)
        for rel in journal["deletes"]:
            (root / rel).unlink(missing_ok=True)
        journal_path.unlink()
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
