"""``verify(root)``: compare a dataset folder, file by file, with its content manifest
(``manifest``) — the check to run on a copy received from another machine."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Callable

from dipa_cli.dataset import layout, manifest, paths
from dipa_cli.dataset.storage import reading
from dipa_cli.errors import DatasetError


@dataclass
class VerifyReport:
    checked: int
    problems: list[str] = field(default_factory=list)
    """Missing, truncated, altered and unlisted covered files: the copy is not the original."""
    notes: list[str] = field(default_factory=list)
    """Files that are not covered by the manifest (see the module docstring)."""


def verify(root: str | Path) -> VerifyReport:
    """Compare every file under ``root`` with the manifest, one line per difference. Reads
    nothing but the manifest and the bytes, so it works on a copy too damaged to open."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder" if root.exists() else f"{root} does not exist")
    with reading(root):  # an interrupted commit is finished first, as any reader does
        return _compare(root)


def _compare(root: Path) -> VerifyReport:
    files = manifest.load(root)
    if files is None:
        raise DatasetError(f"{root} has no {layout.MANIFEST.as_posix()} (written before dipa kept one); "
                           f"the next collect, train or update-disturbance on it writes one")
    report = VerifyReport(checked=len(files))
    report.problems += [f"link: {link.relative_to(root)} (a dataset may not hold links; nothing behind it was read)"
                        for link in paths.links_under(root)]
    present = set(manifest.files_under(root, Path(".")))
    stale = _stale_checkpoints(root)

    def problem(text: str, rel: str) -> None:
        if stale(rel):
            report.notes.append(f"{text} — in a checkpoint set that is not current (replaced, or left by a "
                                f"killed training); nothing reads it and the next training removes it")
        else:
            report.problems.append(text)

    for rel, want in files.items():
        path = root / rel
        if rel not in present:
            problem(f"missing: {rel}", rel)
            continue
        size = path.stat().st_size
        if size < want["size"]:
            problem(f"truncated: {rel} ({size} of {want['size']} bytes)", rel)
        elif size != want["size"] or manifest.file_entry(path)["sha256"] != want["sha256"]:
            problem(f"altered: {rel} (content differs from the manifest)", rel)
    for rel in sorted(present - set(files)):
        if _CROSSFIT.fullmatch(rel):
            report.notes.append(f"unlisted: {rel} — in a cross-fitting folder that an interrupted held-out Σ "
                                f"update put in place; only that update reads it, and running it again records it")
        elif manifest.is_covered(rel):
            problem(f"unlisted: {rel}", rel)
        elif rel not in manifest.NOT_CONTENT and not manifest.is_temporary(PurePosixPath(rel)):
            report.notes.append(f"unlisted (not covered by the manifest): {rel}")
    return report


_CHECKPOINT = re.compile(r"dipa/policies/(iter-\d{3,})/((set|seed)-[0-9a-f]+)/.+")
_CROSSFIT = re.compile(r"dipa/policies/iter-\d{3,}/crossfit/.+")
"""A held-out Σ update drops its cross-fitting folder's entries before it replaces the folder
(``checkpoints.new_crossfit``) and records the new one after: killed between, the files are
unlisted, never altered."""


def _stale_checkpoints(root: Path) -> Callable[[str], bool]:
    """Whether a file is in a checkpoint folder its iteration's ``current.json`` does not name
    (a replaced set, one a killed training renamed into place before its switch, a seed folder
    of the layout before sets): what the next training removes. An iteration without a
    readable ``current.json`` has none."""
    current: dict[str, str | None] = {}

    def stale(rel: str) -> bool:
        match = _CHECKPOINT.fullmatch(rel)
        if not match:
            return False
        iteration = match.group(1)
        if iteration not in current:
            path = root / manifest.RECORDED_ARTIFACTS / iteration / "current.json"
            try:
                pointer = paths.read_json(path) if path.exists() else None
            except DatasetError:
                pointer = None
            name = pointer.get("set") if isinstance(pointer, dict) else None
            current[iteration] = name if isinstance(name, str) else None
        return current[iteration] is not None and match.group(2) != current[iteration]

    return stale
