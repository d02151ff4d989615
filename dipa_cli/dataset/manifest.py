"""``meta/manifest.json``: the size and sha256 of every file of a dataset, to check a copy.

Covered, and required to be listed:

- every file under ``data/``, ``meta/`` and ``videos/``, except the writer lock, the commit journal,
  the record of checked files (``checked``), uncommitted temporary files and the manifest itself;
- every file under ``dipa/policies/`` (checkpoints and cross-fitting models), recorded by
  ``DipaDataset.record_artifacts`` when training or the Σ update finishes under the lock.

Other files under ``dipa/`` (evaluations, run timing, reports) are written by commands that
do not hold the writer lock, sometimes several at once; they are not covered, and ``verify``
(in ``dataset.verify``) names them as unlisted notes rather than failing on them.

The manifest is never rebuilt from the whole folder: each commit of ``storage.Transaction``
replaces the entries of the files it writes and drops those of the files it deletes, and
the new manifest is one of the renames of the same journal, so it changes exactly when the
files do (a dataset written before manifests existed is scanned once, at its first commit).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path, PurePosixPath

from dipa_cli import limits
from dipa_cli.dataset import layout, paths
from dipa_cli.errors import DatasetError

FORMAT = "dipa-manifest"
VERSION = 1
RECORDED_ARTIFACTS = layout.ARTIFACTS_DIR / "policies"
NOT_CONTENT = {str(layout.LOCK), str(layout.JOURNAL), str(layout.MANIFEST), str(layout.CHECKED)}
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


def is_temporary(rel: PurePosixPath) -> bool:
    # dipa's temporaries carry TMP_MARK; ".<name>.<random>.tmp" is what trainings wrote before they
    # used storage.tmp_name, which a killed one may have left in a dataset
    return layout.TMP_MARK in rel.name or (rel.name.startswith(".") and rel.name.endswith(".tmp"))


def is_covered(rel: str) -> bool:
    """Whether the file at ``rel`` (relative to the dataset root) must be listed."""
    path = PurePosixPath(rel)
    if rel in NOT_CONTENT or is_temporary(path):
        return False
    top = path.parts[0]
    if top in (layout.DATA_DIR.name, "meta", layout.VIDEO_DIR.name):
        return True
    return is_recorded_artifact(rel)


def files_under(root: Path, folder: Path) -> list[str]:
    """Relative paths (POSIX) of the regular files under ``root / folder``, sorted; links are
    neither followed nor listed."""
    return sorted(p.relative_to(root).as_posix() for p in (root / folder).rglob("*")
                  if p.is_file() and not p.is_symlink())


def load(root: Path) -> dict[str, dict] | None:
    """The manifest's entries (path → size, sha256), or None when the dataset has none."""
    path = root / layout.MANIFEST
    paths.check_no_links(root, layout.MANIFEST, "the manifest")
    if not path.exists():
        return None
    return read(path)


def read(path: Path) -> dict[str, dict]:
    """The entries of the manifest file at ``path`` (the dataset's, or one a journal stages)."""
    advice = "check the copy with the original, or delete it to rebuild it from the files at the next commit"
    try:
        manifest = paths.read_json(path)
    except DatasetError as err:
        raise DatasetError(f"{path} is not a readable manifest ({str(err).removeprefix(str(path)).strip()}); "
                           f"{advice}") from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if (not isinstance(manifest, dict) or manifest.get("format") != FORMAT or not isinstance(files, dict)
            or not all(_is_entry(rel, e) for rel, e in files.items())):
        raise DatasetError(f"{path} is not a readable manifest (not a dipa manifest); {advice}")
    if manifest.get("version") != VERSION:
        raise DatasetError(f"{path} is a dipa manifest of version {manifest.get('version')!r}; this dipa reads "
                           f"version {VERSION} — {advice}")
    return files


def _is_entry(rel, entry) -> bool:
    try:
        paths.check_relative(rel, "the manifest")
    except DatasetError:
        return False
    return (isinstance(entry, dict) and type(entry.get("size")) is int and 0 <= entry["size"] <= limits.MAX_FILE_BYTES
            and isinstance(entry.get("sha256"), str) and len(entry["sha256"]) == 64)


def scan(root: Path, *, artifacts: bool = True) -> dict[str, dict]:
    """Entries for every covered file that exists now (once, for a dataset without a manifest);
    without ``artifacts``, only those under ``data/``, ``meta/`` and ``videos/``."""
    found = (files_under(root, layout.DATA_DIR) + files_under(root, Path("meta"))
             + files_under(root, layout.VIDEO_DIR))
    if artifacts:
        found += files_under(root, RECORDED_ARTIFACTS)
    return {rel: file_entry(root / rel) for rel in found if is_covered(rel)}


def is_recorded_artifact(rel: str) -> bool:
    return PurePosixPath(rel).is_relative_to(RECORDED_ARTIFACTS.as_posix())


def encode(files: dict[str, dict]) -> bytes:
    # one line: rewritten on every commit
    return (json.dumps({"format": FORMAT, "version": VERSION, "hash": "sha256",
                        "files": dict(sorted(files.items()))}, separators=(",", ":")) + "\n").encode()
