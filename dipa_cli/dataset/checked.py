"""``meta/.dipa-checked.json``: the data files a writer on this machine has checked against
``rules`` (or written itself, from checked episodes) and that have not changed since, so that
a collection appending to a dataset does not read the whole dataset again.

Each file's entry holds what ``os.stat`` said of it when it was checked — device, inode, size,
modification and change times (st_ctime: the kernel sets it on every write, truncation, rename or
``utime`` and no call sets it back) — the rules it was checked under (a digest of ``rules``' source
and of the metadata the rules read: features, mode table, takeover) and the episodes it holds with
their iterations. A writer opening the dataset trusts an entry only when all of these still hold:
the same stat, the same rules digest, each of its episodes one that ``meta/info.json`` counts and
``meta/dipa.json`` records with that iteration, and a change time earlier than the record's own
(a file changed in the same clock tick as the record was written is read again). Any other file,
and every file of a dataset copied, unpacked or downloaded here (new inodes and change times), is
read and checked in full. A record that is unreadable or malformed is ignored: it is only ever a
reason to read less, never to accept more.

What it does not catch: bytes changed below the file system (a disk's bit rot, a write to the
block device) — ``dipa dataset verify`` compares every byte with the manifest's sha256 — and a
process of this machine, with write access to the folder, that edits a file and forges the record
to match it (it could as well edit the rules' inputs).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from dipa_cli import limits
from dipa_cli.dataset import layout, paths, rules
from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DatasetError

FORMAT = "dipa-checked"
VERSION = 1
_RULES_SOURCE = hashlib.sha256(Path(rules.__file__).read_bytes()).hexdigest()
"""A new or changed rule invalidates every entry checked under the old ones."""


def fingerprint(path: Path) -> list[int]:
    st = os.stat(path, follow_symlinks=False)
    return [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]


def rules_digest(frame_rules: rules.FrameRules) -> str:
    """What the frame rules of a data file depend on, but for the episodes it holds."""
    return hashlib.sha256(json.dumps([_RULES_SOURCE, frame_rules.features, sorted(frame_rules.mode_ids),
                                      list(frame_rules.manual_modes), frame_rules.takeover],
                                     sort_keys=True).encode()).hexdigest()


def entry(stat: list[int], digest: str, episode_index: np.ndarray, iteration: np.ndarray) -> dict:
    """The entry of a data file that passed the rules: ``stat`` taken before it was read (a
    change while it was read then shows at the next open), its episodes and their iterations."""
    return {"stat": stat, "rules": digest,
            "episodes": [[int(episode_index[lo]), int(iteration[lo])] for lo, _ in rules.episode_bounds(episode_index)]}


def load(root: Path) -> dict[str, dict]:
    """The entries of the record that may be trusted as far as the record itself goes (see
    ``still_holds`` for each file); {} when there is none or it is malformed."""
    path = root / layout.CHECKED
    paths.check_no_links(root, layout.CHECKED, "the dataset")
    if not path.exists():
        return {}
    raw = paths.read_file(path, limits.MAX_METADATA_BYTES)  # a FIFO, folder or oversized file: refused in one line
    try:
        data = paths.loads_json(raw, path)
    except DatasetError:
        return {}
    files = data.get("files") if isinstance(data, dict) else None
    if not (isinstance(data, dict) and data.get("format") == FORMAT and data.get("version") == VERSION
            and isinstance(files, dict)):
        return {}
    recorded_at = os.stat(path).st_ctime_ns
    return {rel: e for rel, e in files.items() if _is_entry(e) and e["stat"][4] < recorded_at}


def _is_entry(e) -> bool:
    return (isinstance(e, dict) and isinstance(e.get("stat"), list) and len(e["stat"]) == 5
            and all(type(v) is int for v in e["stat"]) and isinstance(e.get("rules"), str)
            and isinstance(e.get("episodes"), list)
            and all(isinstance(p, list) and len(p) == 2 and all(type(v) is int for v in p) for p in e["episodes"]))


def still_holds(e: dict, path: Path, digest: str, frame_rules: rules.FrameRules) -> bool:
    """Whether the data file at ``path`` is as it was when ``e`` was recorded, under the same
    rules, holding episodes the metadata still records with the same iterations."""
    try:
        stat = fingerprint(path)
    except OSError:
        return False
    return stat == e["stat"] and e["rules"] == digest and all(
        0 <= index < frame_rules.num_episodes and frame_rules.iterations.get(index) == iteration
        for index, iteration in e["episodes"])


def save(root: Path, entries: dict[str, dict]) -> None:
    """Replace the record with ``entries`` (the writer does when it closes, if it committed data
    files). Its change time must come after every entry's for ``load`` to trust them, so on a file
    system whose clock ticks coarsely it is written again in the next tick. A record that cannot be
    written (disk full) costs the next append a full read, nothing else."""
    data = dumps_json({"format": FORMAT, "version": VERSION, "files": dict(sorted(entries.items()))}, indent=None)
    newest = max((e["stat"][4] for e in entries.values()), default=0)
    path = root / layout.CHECKED
    with contextlib.suppress(OSError):
        for _ in range(50):
            write_bytes_atomic(path, data)
            if os.stat(path).st_ctime_ns > newest:
                return
            time.sleep(0.001)
