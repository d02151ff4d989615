"""``meta/manifest.json``: the size and sha256 of every file of a dataset, to check a copy.

Covered, and required to be listed:

- every file under ``data/`` and ``meta/``, except the writer lock, the commit journal,
  uncommitted temporary files and the manifest itself;
- every file under ``dipa/policies/`` (checkpoints and cross-fitting models), recorded by
  ``DipaDataset.record_artifacts`` when training or the Σ update finishes under the lock.

Other files under ``dipa/`` (evaluations, run timing, reports) are written by commands that
do not hold the writer lock, sometimes several at once; they are not covered, and ``verify``
names them as unlisted notes rather than failing on them.

The manifest is never rebuilt from the whole folder: each commit of ``storage.Transaction``
replaces the entries of the files it writes and drops those of the files it deletes, and
the new manifest is one of the renames of the same journal, so it changes exactly when the
files do (a dataset written before manifests existed is scanned once, at its first commit).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from dipa_cli.dataset import layout
from dipa_cli.errors import DatasetError

FORMAT = "dipa-manifest"
VERSION = 1
RECORDED_ARTIFACTS = layout.ARTIFACTS_DIR / "policies"
_NOT_CONTENT = {str(layout.LOCK), str(layout.JOURNAL), str(layout.MANIFEST)}
_BLOCK = 1 << 20


def bytes_entry(data: bytes) -> dict:
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def file_entry(path: Path) -> dict:
    digest, size = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            digest.update(block)
            size += len(block)
    return {"size": size, "sha256": digest.hexdigest()}


def _is_temporary(rel: PurePosixPath) -> bool:
    # dipa's own temporaries carry TMP_MARK; the trainer's are ".<name>.<random>.tmp"
    return layout.TMP_MARK in rel.name or (rel.name.startswith(".") and rel.name.endswith(".tmp"))


def is_covered(rel: str) -> bool:
    """Whether the file at ``rel`` (relative to the dataset root) must be listed."""
    path = PurePosixPath(rel)
    if rel in _NOT_CONTENT or _is_temporary(path):
        return False
    top = path.parts[0]
    if top in (layout.DATA_DIR.name, "meta"):
        return True
    return path.is_relative_to(RECORDED_ARTIFACTS.as_posix())


def files_under(root: Path, folder: Path) -> list[str]:
    """Relative paths (POSIX) of the regular files under ``root / folder``, sorted."""
    return sorted(p.relative_to(root).as_posix() for p in (root / folder).rglob("*") if p.is_file())


def load(root: Path) -> dict[str, dict] | None:
    """The manifest's entries (path → size, sha256), or None when the dataset has none."""
    path = root / layout.MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text())
        if manifest.get("format") != FORMAT or not isinstance(manifest.get("files"), dict):
            raise ValueError("not a dipa manifest")
    except (ValueError, UnicodeDecodeError, AttributeError) as err:
        raise DatasetError(f"{path} is not a readable manifest ({err}); check the copy with the original, "
                           f"or delete it to rebuild it from the files at the next commit") from None
    return manifest["files"]


def scan(root: Path) -> dict[str, dict]:
    """Entries for every covered file that exists now (once, for a dataset without a manifest)."""
    found = files_under(root, layout.DATA_DIR) + files_under(root, Path("meta"))
    found += files_under(root, RECORDED_ARTIFACTS)
    return {rel: file_entry(root / rel) for rel in found if is_covered(rel)}


def encode(files: dict[str, dict]) -> bytes:
    # one line: rewritten on every commit
    return (json.dumps({"format": FORMAT, "version": VERSION, "hash": "sha256",
                        "files": dict(sorted(files.items()))}, separators=(",", ":")) + "\n").encode()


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
    from dipa_cli.dataset.dataset import recover_if_unlocked
    from dipa_cli.dataset.storage import needs_recovery

    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder" if root.exists() else f"{root} does not exist")
    if needs_recovery(root):  # a commit was interrupted: finish it first, as any reader does
        recover_if_unlocked(root)
    files = load(root)
    if files is None:
        raise DatasetError(f"{root} has no {layout.MANIFEST.as_posix()} (written before dipa kept one); "
                           f"the next collect, train or update-disturbance on it writes one")
    report = VerifyReport(checked=len(files))
    present = set(files_under(root, Path(".")))
    for rel, want in files.items():
        path = root / rel
        if rel not in present:
            report.problems.append(f"missing: {rel}")
            continue
        size = path.stat().st_size
        if size < want["size"]:
            report.problems.append(f"truncated: {rel} ({size} of {want['size']} bytes)")
        elif size != want["size"] or file_entry(path)["sha256"] != want["sha256"]:
            report.problems.append(f"altered: {rel} (content differs from the manifest)")
    for rel in sorted(present - set(files)):
        if is_covered(rel):
            report.problems.append(f"unlisted: {rel}")
        elif rel not in _NOT_CONTENT and not _is_temporary(PurePosixPath(rel)):
            report.notes.append(f"unlisted (not covered by the manifest): {rel}")
    return report
