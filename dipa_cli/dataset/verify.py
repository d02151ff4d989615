"""``verify(root)``: compare a dataset folder, file by file, with its content manifest
(``manifest``) — the check to run on a copy received from another machine."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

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
    for rel, want in files.items():
        path = root / rel
        if rel not in present:
            report.problems.append(f"missing: {rel}")
            continue
        size = path.stat().st_size
        if size < want["size"]:
            report.problems.append(f"truncated: {rel} ({size} of {want['size']} bytes)")
        elif size != want["size"] or manifest.file_entry(path)["sha256"] != want["sha256"]:
            report.problems.append(f"altered: {rel} (content differs from the manifest)")
    for rel in sorted(present - set(files)):
        if manifest.is_covered(rel):
            report.problems.append(f"unlisted: {rel}")
        elif rel not in manifest.NOT_CONTENT and not manifest.is_temporary(PurePosixPath(rel)):
            report.notes.append(f"unlisted (not covered by the manifest): {rel}")
    return report
