"""Paths inside a dataset folder, and the files they name, checked: a dataset, journal, manifest, checkpoint or option
may come from another machine, and nothing it names may lead outside the folder.

A relative path is accepted when it has no absolute prefix, no ``..``, ``.`` or empty part and
no NUL, and no part of it below the folder is a symbolic link (a link could point anywhere; a
copied dataset has no reason to hold one). The folder itself may be a link: the user named it.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import tomllib
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from dipa_cli import limits
from dipa_cli.errors import DatasetError

NAME_MAX = 255
"""Bytes of one file or folder name on the file systems dipa writes to."""


def check_name(name: str, what: str) -> str:
    """``name`` as one plain file or folder name: printable (no newline, tab or other control
    character), at most ``NAME_MAX`` bytes, no separators, not ``.``/``..``, not hidden."""
    if (not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name
            or not name.isprintable() or name.startswith(".") or len(name.encode("utf-8", "replace")) > NAME_MAX):
        shown = name if not isinstance(name, str) or len(name) <= 80 else name[:80] + "…"
        raise DatasetError(f"{what} {shown!r} is not a plain name (printable letters, digits, '-', '_', '.', at most "
                           f"{NAME_MAX} bytes; no '/', no leading '.')")
    return name


def check_relative(relative: str | PurePosixPath, what: str) -> PurePosixPath:
    """``relative`` as a POSIX path that stays below the folder it is relative to."""
    text = str(relative)
    path = PurePosixPath(text)
    if (not text or "\0" in text or "\\" in text or path.is_absolute()
            or any(part in ("..", ".", "") for part in text.split("/"))):
        raise DatasetError(f"{what} names {text!r}, which is not a path inside the dataset")
    return path


def inside(root: Path, relative: str | PurePosixPath, what: str) -> Path:
    """``root / relative`` after checking the path (``check_relative``) and that no existing
    part of it below ``root`` is a symbolic link."""
    rel = check_relative(relative, what)
    check_no_links(root, rel, what)
    return Path(root, *rel.parts)


def check_recording_target(out: Path, root: Path, option: str) -> Path:
    """``out``, the file a recording of the dataset at ``root`` is written to (``option`` says
    which option names it, and what): refused inside the dataset, which it would change, and at
    a folder."""
    out = Path(out)
    if out.resolve().is_relative_to(Path(root).resolve()):
        raise DatasetError(f"{out} is inside the dataset {root}; write the recording elsewhere")
    if out.is_dir():
        raise DatasetError(f"{out} is a folder; {option} to write")
    return out


def check_no_links(root: Path, relative: PurePosixPath | Path, what: str) -> None:
    """Refuse when any existing part of ``root / relative`` below ``root`` is a symbolic link."""
    current = os.fspath(root)
    for part in Path(relative).parts:
        current = os.path.join(current, part)
        try:
            mode = os.lstat(current).st_mode
        except (FileNotFoundError, NotADirectoryError):
            return
        if stat.S_ISLNK(mode):
            raise DatasetError(f"{what}: {current} is a symbolic link; a dataset may not hold links "
                               f"(copy the files in instead)")


def links_under(root: Path) -> list[Path]:
    """Every symbolic link below ``root`` (not following them), sorted."""
    found = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            path = Path(dirpath, name)
            if path.is_symlink():
                found.append(path)
    return sorted(found)


def check_regular_file(path: Path) -> Path:
    """``path`` when it is a regular file, refused in one line before anything opens it when it is
    a link, a FIFO (opening one blocks until a writer comes), a device, a folder or empty. For the
    files a library opens by name (parquet, mp4, safetensors, MCAP: none is valid empty, and a file
    under /proc that says it is empty may block or consume what it gives, as /proc/kmsg does);
    ``read_file`` checks its own."""
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        raise DatasetError(f"{path} is missing") from None
    except OSError as err:
        raise DatasetError(f"{path} cannot be read: {err.strerror}") from None
    if stat.S_ISLNK(info.st_mode):
        raise DatasetError(f"{path} is a symbolic link; a dataset may not hold links (copy the file in instead)")
    _check_regular_mode(path, info.st_mode)
    if info.st_size == 0:
        raise DatasetError(f"{path} is empty (0 bytes, as the kernel's files under /proc say they are); "
                           f"nothing was read")
    return path


def check_can_write(root: Path, target: Path) -> None:
    """Refuse, before any work is done for it, a ``target`` under ``root`` (a file or folder to
    be made) whose nearest existing folder cannot be written: a read-only copy or mount."""
    folder = target
    while not os.path.lexists(folder) and folder != root and folder != folder.parent:
        folder = folder.parent
    if not os.access(folder, os.W_OK):
        raise DatasetError(f"{root} is read-only here; {target.relative_to(root)} cannot be written — "
                           f"copy it to a folder you can write to")


def _check_regular_mode(path: Path, mode: int) -> None:
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
        raise DatasetError(f"{path} is not a regular file ({kind}); nothing was read — move it out of the way")


def check_no_links_under(root: Path) -> None:
    """Refuse a folder from elsewhere (a dataset, an import's source) that holds a symbolic link
    anywhere below it: a link could point anywhere, and nothing behind one is read."""
    links = links_under(root)
    if links:
        raise DatasetError(f"{links[0]} is a symbolic link; a dataset may not hold links "
                           f"(copy the files in instead){f' ({len(links) - 1} more)' if len(links) > 1 else ''}")


def open_regular(path: Path, *, missing: str | None = None, empty: bool = False) -> BinaryIO:
    """``path`` opened for reading, refused when it is a link, not a regular file (a FIFO would
    block), a device, or empty unless ``empty`` (no parquet, mp4, safetensors or MCAP file is
    valid empty, and a file under /proc that says it is empty may block or consume what it
    gives): opened once and the opened file checked (``fstat``), so a link swapped in after a
    check by name cannot lead elsewhere. Libraries that take a file object read this one; those
    that take only a name get ``fd_path`` of it."""
    try:
        # O_NONBLOCK: opening a FIFO must not wait for a writer; fstat then refuses it
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except FileNotFoundError:
        raise DatasetError(missing or f"{path} is missing") from None
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise DatasetError(f"{path} is a symbolic link; a dataset may not hold links "
                               f"(copy the file in instead)") from None
        raise DatasetError(f"{path} cannot be read: {err.strerror}") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        _check_regular_mode(path, info.st_mode)
    if info.st_size == 0 and not empty:
        os.close(fd)
        raise DatasetError(f"{path} is empty (0 bytes, as the kernel's files under /proc say they are); "
                           f"nothing was read")
    return os.fdopen(fd, "rb")


def fd_path(f: BinaryIO) -> str:
    """A name of the file ``f`` has open (Linux's ``/proc/self/fd``), for a library that opens
    files only by name: it names the opened file, whatever the path now holds."""
    return f"/proc/self/fd/{f.fileno()}"


def read_file(path: Path, limit: int, *, missing: str | None = None) -> bytes:
    """The bytes of ``path``, refused unread when it is a link, not a regular file (a FIFO
    would block), or over ``limit`` bytes; an empty file is not read (``b""``: a file under
    /proc says it is empty and may give endless bytes)."""
    with open_regular(path, missing=missing, empty=True) as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return b""
        if size > limit:
            raise DatasetError(f"{path} is {size} bytes, more than the {limit} a file of its "
                               f"kind may have; refused unread")
        data = f.read(limit + 1)
    if len(data) > limit:
        raise DatasetError(f"{path} grew beyond {limit} bytes while being read")
    return data


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text} is out of range")
    return value


def _no_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def loads_json(data: bytes, path: Path):
    """``data`` as strict JSON: NaN, infinities and numbers beyond float range are refused."""
    try:
        return json.loads(data, parse_float=_finite_float, parse_constant=_no_constant)
    except (ValueError, RecursionError) as err:  # UnicodeDecodeError and JSONDecodeError included
        raise DatasetError(f"{path} is not valid JSON: {str(err).splitlines()[0][:160]}") from None


def read_json(path: Path, max_bytes: int | None = None):
    """The strict JSON value in the regular file ``path`` of at most ``max_bytes``
    (``limits.MAX_METADATA_BYTES``), each failure as one line."""
    return loads_json(read_file(path, limits.MAX_METADATA_BYTES if max_bytes is None else max_bytes), path)


def read_toml(path: Path, what: str) -> dict:
    """The TOML table in the regular file ``path`` of at most ``limits.MAX_TASK_FILE_BYTES``
    (a task file, a rules file), each failure as one line naming it ``what``."""
    data = read_file(Path(path), limits.MAX_TASK_FILE_BYTES, missing=f"{what} {path} does not exist")
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as err:
        raise DatasetError(f"{what} {path} is not valid TOML: {str(err).splitlines()[0][:160]}") from None
