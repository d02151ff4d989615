"""Atomic multi-file commits, the single-writer lock and the readers' snapshot lock.

An append changes several files (a data file, an episodes file, info.json, stats.json,
dipa.json). Each is first written completely under a temporary name that LeRobot's globs
ignore; then a journal naming every pending rename and deletion is put in place with one
``os.replace`` — the commit point — and the renames follow. A process killed before the
journal lands leaves only temporary files (swept by the next writer); killed after, the
next open rolls the journal forward. Like SQLite's hot journal, recovery runs on open.
The content manifest (``manifest``) is one more staged file of every commit.

A journal found in a folder may come from another machine: it is checked (every path a
known dataset file below the folder, no links on the way, each temporary the sibling of its
final name) before anything of it is applied, and a malformed one is reported, never applied.

The writer holds ``meta/.dipa.lock`` for as long as it is open. While it lands a commit it
also holds an exclusive ``flock`` on the ``meta/`` folder itself; readers (validate, verify,
info) hold a shared one on the same folder while they read, so they see the files of one
commit, never a commit half-landed.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Iterator

from dipa_cli import limits
from dipa_cli.dataset import layout, manifest, paths
from dipa_cli.errors import DatasetError, DatasetLockedError

# a temporary: the final name, the mark, the writing process and a random part
_TMP_SUFFIX = re.compile(rf"{re.escape(layout.TMP_MARK)}(\d+)-[0-9a-f]{{8}}$")
_COMMITTED_FILES = re.compile(
    r"^(meta/(info\.json|stats\.json|dipa\.json|manifest\.json|tasks\.parquet)"
    r"|(data|meta/episodes)/chunk-\d{3,}/file-\d{3,}\.parquet"
    r"|videos/observation\.images\.[A-Za-z0-9_-]+/chunk-\d{3,}/file-\d{3,}\.mp4"
    r"|dipa/policies/iter-\d{3,}/current\.json)$")  # a checkpoint set's switch lands with its manifest entries
_DELETABLE_FILES = re.compile(r"^((data|meta/episodes)/chunk-\d{3,}/file-\d{3,}\.parquet"
                              r"|videos/observation\.images\.[A-Za-z0-9_-]+/chunk-\d{3,}/file-\d{3,}\.mp4)$")


def tmp_name(final: Path) -> Path:
    """A temporary sibling of ``final`` that names the writing process (see ``sweep_stale_siblings``)."""
    return final.with_name(f"{final.name}{layout.TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")


def new_temporary(final: Path) -> Path:
    """A new, empty temporary sibling of ``final`` (``tmp_name``) to write it under, those of killed
    writers swept first: made before anything is written, so that a folder where no file can be
    made (``/proc``, one below a file) is said in one line naming ``final``."""
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale_siblings(final)
        tmp = tmp_name(final)
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
    except OSError as err:
        raise DatasetError(f"{final} cannot be written there: {err.strerror or err}") from None
    return tmp


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` in one step (for files outside a multi-file commit)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_name(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale_siblings(final: Path) -> None:
    """Remove temporaries of ``final`` (files ``name.tmp-PID-…``, staging folders
    ``.name.tmp-PID-…``) left by processes of this host that no longer run."""
    parent = final.parent
    if not parent.is_dir():
        return
    for entry in os.scandir(parent):
        name = entry.name
        base = name[1:] if name.startswith(".") else name
        match = _TMP_SUFFIX.search(base)
        if not match or base[:match.start()] != final.name or _process_alive(int(match.group(1))):
            continue
        if entry.is_dir(follow_symlinks=False):
            shutil.rmtree(entry.path, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)


@contextlib.contextmanager
def new_folder(final: Path) -> Iterator[Path]:
    """Build a new folder under a temporary name beside ``final`` and rename it into place
    when the block succeeds: a failed or interrupted build leaves no ``final``, and the
    staging folders of builds that were killed are swept by the next one."""
    final.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_siblings(final)
    staging = final.with_name(f".{tmp_name(final).name}")
    try:
        yield staging
        os.rename(staging, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def dumps_json(obj, indent: int | None = 2) -> bytes:
    """JSON as written to disk; files rewritten on every append pass ``indent=None``."""
    return (json.dumps(obj, indent=indent, allow_nan=False) + "\n").encode()


# Snapshot lock -----------------------------------------------------------------------------

@contextlib.contextmanager
def _meta_flock(root: Path, operation: int) -> Iterator[None]:
    paths.check_no_links(root, Path("meta"), "the dataset")
    try:
        fd = os.open(root / "meta", os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    except (FileNotFoundError, NotADirectoryError):  # not a dataset: the caller's checks say so
        yield
        return
    try:
        deadline = time.monotonic() + COMMIT_WAIT_S
        while True:
            try:
                fcntl.flock(fd, operation | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    what = "readers" if operation == fcntl.LOCK_EX else "a writer"
                    raise DatasetError(f"{root}: {what} held the dataset for over {COMMIT_WAIT_S:.0f} s; "
                                       f"nothing was changed, try again") from None
                time.sleep(0.005)
        yield
    finally:
        os.close(fd)  # closing releases the flock


COMMIT_WAIT_S = 120.0
"""How long a commit waits for readers to finish (and a reader for a commit): a reader that
iterates episodes while its own thread writes the same dataset would otherwise wait forever."""


def committing(root: Path):
    """Held by the writer while a journal lands and is applied."""
    return _meta_flock(root, fcntl.LOCK_EX)


@contextlib.contextmanager
def reading(root: str | Path) -> Iterator[None]:
    """A consistent view of the dataset at ``root`` for the block: no commit lands meanwhile.
    A commit that a dead writer left half-applied is finished first (when nobody writes)."""
    root = Path(root)
    deadline = time.monotonic() + 5.0
    while True:
        with _meta_flock(root, fcntl.LOCK_SH):
            if not (root / layout.JOURNAL).exists():
                yield
                return
        if not recover_if_unlocked(root) and time.monotonic() > deadline:
            raise DatasetError(f"{root} has an unfinished commit and is being written by another process; "
                               f"try again when it is done")
        time.sleep(0.01)


# Transactions ------------------------------------------------------------------------------

class Transaction:
    """Stage new file contents and deletions, then apply them all or none, together with the
    manifest entries of exactly those files.

    With ``reseal`` the manifest's entries of ``data/``, ``meta/`` and ``videos/`` are instead
    rebuilt from the files as they are at the commit (the folder was edited by another tool and
    validated since); entries of recorded artifacts are kept as they were."""

    def __init__(self, root: Path, *, reseal: bool = False):
        self.root = root
        self._reseal = reseal
        self._renames: list[tuple[str, str]] = []
        self._deletes: list[str] = []
        self._entries: dict[str, dict] = {}  # manifest entries of content staged as bytes
        self._recorded: list[Path] = []
        self._forgotten: list[Path] = []
        self._landed = False

    def __enter__(self) -> "Transaction":
        return self

    def __exit__(self, kind, *_) -> None:
        """A block that fails while staging (a full disk, a refused value) leaves no temporaries."""
        if kind is not None:
            self.abort()

    def stage_path(self, relative: Path) -> Path:
        """A temporary path to write the new content of ``relative`` into."""
        final = paths.inside(self.root, relative.as_posix(), "a commit")
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = tmp_name(final)
        self._renames.append((f"{relative.as_posix()}{tmp.name[len(final.name):]}", str(relative)))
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

    def forget(self, folder: Path) -> None:
        """Drop the manifest's entries of the files under ``folder``, which stay where they are
        (``verify`` then notes them as unlisted): before a folder is replaced outside any commit."""
        self._forgotten.append(Path(folder))

    def commit(self) -> None:
        try:
            self._stage_manifest()
            journal = {"renames": self._renames, "deletes": self._deletes}
            check_journal(self.root, journal, staged=True)
        except BaseException:
            self.abort()
            raise
        try:
            with committing(self.root):
                write_bytes_atomic(self.root / layout.JOURNAL, dumps_json(journal))
                self._landed = True
                # no sweep for leftovers here: the writer swept them when it opened the dataset
                _apply(self.root, journal)
        except BaseException:
            self.abort()
            raise

    def _stage_manifest(self) -> None:
        files = manifest.load(self.root)
        if files is None:
            files = manifest.scan(self.root)
        elif self._reseal:
            files = {rel: e for rel, e in files.items() if manifest.is_recorded_artifact(rel)}
            files |= manifest.scan(self.root, artifacts=False)
        for folder in self._recorded:  # first: a file staged in a recorded folder is listed as staged
            prefix = f"{folder.as_posix()}/"
            files = {rel: e for rel, e in files.items() if not rel.startswith(prefix)}
            files |= {rel: manifest.file_entry(self.root / rel)
                      for rel in manifest.files_under(self.root, folder) if manifest.is_covered(rel)}
        for folder in self._forgotten:
            files = {rel: e for rel, e in files.items() if not rel.startswith(f"{folder.as_posix()}/")}
        for tmp, final in self._renames:
            files[final] = self._entries.get(final) or manifest.file_entry(self.root / tmp)
        for rel in self._deletes:
            files.pop(rel, None)
        self.stage_path(layout.MANIFEST).write_bytes(manifest.encode(files))
        self._renames.insert(0, self._renames.pop())  # first: the last rename (info.json) marks a dataset

    def abort(self) -> None:
        if self._landed:  # after the commit point the journal owns the temporaries
            return
        for tmp, _ in self._renames:
            (self.root / tmp).unlink(missing_ok=True)
        self._renames.clear()
        self._deletes.clear()
        self._entries.clear()
        self._recorded.clear()
        self._forgotten.clear()


def check_journal(root: Path, journal, *, staged: bool = False) -> None:
    """Raise ``DatasetError`` unless ``journal`` only renames temporaries onto known dataset
    files beside them and deletes known data files, all below ``root`` and through no link
    (``staged``: a journal of this process's staging, whose renames' paths were checked for
    links when they were staged)."""
    inside = (lambda _root, rel, what: paths.check_relative(rel, what)) if staged else paths.inside
    where = f"{root / layout.JOURNAL}"
    if (not isinstance(journal, dict) or set(journal) != {"renames", "deletes"}
            or not isinstance(journal["renames"], list) or not isinstance(journal["deletes"], list)):
        raise DatasetError(f"{where} is not a commit journal (expected renames and deletes lists); "
                           f"nothing of it was applied")
    for pair in journal["renames"]:
        if not (isinstance(pair, (list, tuple)) and len(pair) == 2 and all(isinstance(p, str) for p in pair)):
            raise DatasetError(f"{where}: a rename is not a pair of paths; nothing of it was applied")
        tmp, final = pair
        inside(root, tmp, where)
        inside(root, final, where)
        match = _TMP_SUFFIX.search(tmp)
        if not _COMMITTED_FILES.match(final) or not match or tmp[:match.start()] != final:
            raise DatasetError(f"{where} renames {tmp!r} onto {final!r}, which is not a dataset file's "
                               f"temporary; nothing of it was applied")
    for rel in journal["deletes"]:
        if not isinstance(rel, str) or not _DELETABLE_FILES.match(rel):
            raise DatasetError(f"{where} deletes {rel!r}, which is not a data file; nothing of it was applied")
        paths.inside(root, rel, where)
    if journal["deletes"]:
        _check_deletes_replaced(root, journal, where)


def _check_deletes_replaced(root: Path, journal: dict, where: str) -> None:
    """A commit deletes only what it replaces: every file it deletes is absent from the
    manifest it renames into place (staged beside the journal, or already renamed when the
    commit was interrupted). A journal that deletes a file its own commit still lists, or
    deletes without renaming a manifest, is not one dipa wrote."""
    staged = [tmp for tmp, final in journal["renames"] if final == layout.MANIFEST.as_posix()]
    fix = ("nothing of it was applied — if no dipa was interrupted writing this dataset, move the journal "
           f"out of it and run `dipa dataset verify --dataset {root}`")
    path = root / staged[0] if staged and (root / staged[0]).exists() else root / layout.MANIFEST
    if not (staged and path.exists()):
        raise DatasetError(f"{where} deletes {journal['deletes'][0]!r} in a commit that writes no manifest; {fix}")
    kept = [rel for rel in journal["deletes"] if rel in manifest.read(path)]
    if kept:
        raise DatasetError(f"{where} deletes {kept[0]!r}, which the commit it completes keeps; {fix}")


def load_journal(root: Path) -> dict | None:
    """The landed journal at ``root``, checked (``check_journal``), or None when there is none."""
    path = root / layout.JOURNAL
    paths.check_no_links(root, layout.JOURNAL, "the commit journal")
    if not path.exists():
        return None
    if path.is_dir():
        raise DatasetError(f"{path} is a folder, not a commit journal; nothing was changed — move it out of "
                           f"the dataset (`mv {path} ELSEWHERE`) and run the command again")
    if path.stat().st_size > limits.MAX_JOURNAL_BYTES:
        raise DatasetError(f"{path} is {path.stat().st_size} bytes, larger than any commit journal; "
                           f"nothing of it was applied")
    try:
        journal = paths.read_json(path, limits.MAX_JOURNAL_BYTES)
    except DatasetError as err:
        raise DatasetError(f"{err}; nothing of it was applied") from None
    check_journal(root, journal)
    return journal


def _apply(root: Path, journal: dict) -> None:
    """Carry out a landed, checked journal (idempotent), then remove it."""
    for tmp, final in journal["renames"]:
        if (root / tmp).exists():
            os.replace(root / tmp, root / final)
    for rel in journal["deletes"]:
        (root / rel).unlink(missing_ok=True)
    (root / layout.JOURNAL).unlink()


def _temporaries(root: Path) -> Iterator[Path]:
    """dipa's temporary files under ``data/``, ``meta/`` and ``videos/`` (links are neither
    followed nor returned: a folder holding links is refused on open)."""
    for top in (layout.DATA_DIR, Path("meta"), layout.VIDEO_DIR):
        for dirpath, _, filenames in os.walk(root / top, followlinks=False):
            for name in filenames:
                if layout.TMP_MARK in name:
                    path = Path(dirpath, name)
                    if not path.is_symlink():
                        yield path


def roll_forward(root: Path) -> None:
    """Finish a committed transaction, then drop leftovers of uncommitted ones. Called with
    the writer lock held."""
    journal = load_journal(root)
    if journal is not None:
        with committing(root):
            _apply(root, journal)
    for leftover in _temporaries(root):
        leftover.unlink(missing_ok=True)


def needs_recovery(root: Path) -> bool:
    return (root / layout.JOURNAL).exists() or next(_temporaries(root), None) is not None


def recover_if_unlocked(root: Path) -> bool:
    """Finish an interrupted commit when no writer is active; False when one is."""
    lock = WriterLock(root)
    try:
        lock.acquire()
    except DatasetLockedError:
        return False
    try:
        roll_forward(root)
    finally:
        lock.release()
    return True


class WriterLock:
    """An exclusive, non-blocking ``flock`` on ``meta/.dipa.lock``; released when the
    holder exits, however it exits."""

    def __init__(self, root: Path):
        self.root = root
        self.path = root / layout.LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        paths.check_no_links(self.root, layout.LOCK, "the writer lock")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as err:
            if err.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise
            raise DatasetError(f"{self.root} is read-only here ({err.strerror}); it cannot be written — "
                               f"copy it to a folder you can write to") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise DatasetLockedError(f"{self.root} is being written by {holder}; wait for it to finish") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"process {os.getpid()} on {os.uname().nodename}".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
