"""Paths inside a dataset folder, and the files they name, checked: a dataset, journal, manifest, checkpoint or option
may come from another machine, and nothing it names may lead outside the folder.

A relative path is accepted when it has no absolute prefix, no ``..``, ``.`` or empty part and
no NUL, and no part of it below the folder is a symbolic link (a link could point anywhere; a
copied dataset has no reason to hold one). The folder itself may be a link: the user named it.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path, PurePosixPath

from dipa_cli.dataset import layout
from dipa_cli.errors import DatasetError


def check_name(name: str, what: str) -> str:
    """``name`` as one plain file or folder name (no separators, not ``.``/``..``, not hidden)."""
    if (not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name
            or "\0" in name or name.startswith(".")):
        raise DatasetError(f"{what} {name!r} is not a plain name (letters, digits, '-', '_', '.'; "
                           f"no '/', no leading '.')")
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


def check_no_links(root: Path, relative: PurePosixPath | Path, what: str) -> None:
    """Refuse when any existing part of ``root / relative`` below ``root`` is a symbolic link."""
    current = Path(root)
    for part in Path(relative).parts:
        current = current / part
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


def read_json(path: Path, what: str | None = None, *, max_bytes: int | None = None):
    """The JSON value in the file at ``path``, refusing links, files over ``max_bytes``
    (``layout.MAX_METADATA_BYTES``) and anything that is not JSON, each as one line."""
    limit = layout.MAX_METADATA_BYTES if max_bytes is None else max_bytes
    name = what or str(path)
    try:
        if stat.S_ISLNK(os.lstat(path).st_mode):
            raise DatasetError(f"{name} is a symbolic link; a dataset may not hold links")
        size = os.stat(path).st_size
        if size > limit:
            raise DatasetError(f"{name} is {size} bytes, more than the {limit} a file of its kind may have")
        with open(path, "rb") as f:
            return json.loads(f.read())
    except FileNotFoundError:
        raise DatasetError(f"{name} is missing") from None
    except IsADirectoryError:
        raise DatasetError(f"{name} is a folder, not a file") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise DatasetError(f"{name} is not valid JSON: {str(err).splitlines()[0]}") from None
