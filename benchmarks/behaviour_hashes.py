"""Hashes of what dipa computes, to show that a change of structure leaves the bytes alone.

    python benchmarks/behaviour_hashes.py --checkout . --out /tmp/hashes-new > new.txt
    python benchmarks/behaviour_hashes.py --checkout /tmp/base --out /tmp/hashes-base > base.txt
    diff base.txt new.txt

Runs the CLI of ``--checkout`` (``python -m dipa_cli`` with that folder first on the path, so
two checkouts can be compared on one machine) and prints one line per artefact: scripted
episodes of every task variant (``collect``, with and without partial automation, and with a
camera), a DIPA loop and a takeover loop on reach (datasets, a checkpoint from ``train``, Σ from
``update-disturbance``, ``evaluate``'s metrics and rollouts), an evaluation on pick_place (whose
judge watches), and a tiny ``dipa run`` (2 methods, 2 iterations).

Bytes are hashed as they are, except what records the clock, the machine or a random name: JSON
files are hashed with the keys in ``VOLATILE`` removed (and a manifest without the hashes of
those JSON files), a parquet file's ``duration_s`` column is left out, and a checkpoint set's
random name reads ``set-<id>``. ``collect`` commits every episode (``--commit-every 0``): by
default it commits what is done every 2 s, and ``meta/stats.json``, merged commit by commit,
differs in the last digits with the grouping, that is with the machine's speed.

``--rehash`` hashes the folders of an earlier call again (after a change to the hashing).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

VOLATILE = {"duration_s", "created", "host", "seconds", "wall_seconds", "step_seconds", "stored_in",
            "dataset", "out", "train_seconds", "time_s", "elapsed_s", "trained_at", "started", "finished"}
"""JSON keys whose values are the clock, the machine or the folder the run wrote to."""
SET_NAME = re.compile(r"set-[0-9a-f]{16}")
"""A checkpoint set's name is random (``learning.checkpoints``): paths and records name it ``set-<id>``."""


def _strip(value):
    if isinstance(value, dict):
        return {SET_NAME.sub("set-<id>", k): _strip(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    if isinstance(value, str):
        return "<path>" if "/tmp/" in value else SET_NAME.sub("set-<id>", value)
    return value


def file_hash(path: Path) -> str:
    if path.suffix == ".json":
        data = _strip(json.loads(path.read_bytes()))
        if path.name == "manifest.json" and isinstance(data, dict):
            data["files"] = {name: ({} if name.endswith(".json") else entry)
                             for name, entry in data.get("files", {}).items()}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        if "duration_s" in table.column_names:
            table = table.drop(["duration_s"])
        return hashlib.sha256(json.dumps(table.to_pydict(), sort_keys=True, default=str).encode()).hexdigest()
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree_hash(root: Path, under: str = "") -> dict[str, str]:
    base = root / under if under else root
    return {SET_NAME.sub("set-<id>", p.relative_to(root).as_posix()): file_hash(p) for p in sorted(base.rglob("*"))
            if p.is_file() and not p.name.startswith(".") and "timing.json" != p.name}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkout", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--rehash", action="store_true")
    args = parser.parse_args()
    checkout, out = args.checkout.resolve(), args.out.resolve()
    if args.rehash:
        print("\n".join(f"{p.name}/{rel} {digest}" for p in sorted(out.iterdir()) if p.is_dir()
                        for rel, digest in tree_hash(p).items()))
        return
    out.mkdir(parents=True, exist_ok=False)
    env = {**os.environ, "PYTHONPATH": str(checkout), "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl",
           "OMP_NUM_THREADS": "1"}

    def dipa(*words) -> None:
        if words[0] == "collect":  # commits by the clock would group episodes by the machine's speed
            words += ("--commit-every", 0)
        subprocess.run([sys.executable, "-m", "dipa_cli", *map(str, words)], env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=out)

    lines: list[str] = []

    def record(name: str, root: Path, under: str = "") -> None:
        for rel, digest in tree_hash(root, under).items():
            lines.append(f"{name}/{rel} {digest}")

    variants = [("reach", "dipa", []), ("reach", "bc", []), ("soil_fill", "dipa", []), ("soil_fill", "bc", []),
                ("soil_flatten", "dipa", []), ("soil_flatten", "bc", [])]
    variants += [("pick_place", method, ["--objects", n]) for n in (1, 2, 3) for method in ("dipa", "bc")]
    variants += [("pick_place", "dipa", ["--threshold", t]) for t in ("xm", "xs")]
    for task, method, options in variants:
        name = "_".join([task, method, *map(str, options)])
        dipa("collect", "--task", task, "--method", method, *options, "--iter", 1, "--episodes", 3,
             "--dataset", out / name)
        record(name, out / name)
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 2, "--camera", "overview",
         "--camera-size", "64x48", "--dataset", out / "reach_camera")
    record("reach_camera", out / "reach_camera")

    for method, task in (("dipa", "reach"), ("bc", "reach"), ("hg-dipa", "reach"),
                         ("hg-dipa-disturbed", "reach"), ("dipa", "pick_place")):
        root = out / f"loop_{task}_{method}"
        dipa("collect", "--task", task, "--method", method, "--iter", 1, "--episodes", 6, "--dataset", root)
        dipa("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", 3, "--device", "cpu")
        if method not in ("bc", "hg-dipa"):  # the methods without a disturbance have no Σ step
            dipa("update-disturbance", "--dataset", root, "--iter", 1)
        dipa("collect", "--task", task, "--method", method, "--iter", 2, "--episodes", 4, "--dataset", root)
        dipa("evaluate", "--dataset", root, "--iter", 1, "--test-episodes", 4, "--workers", 1)
        record(f"loop_{task}_{method}", root)

    dipa("run", "--task", "reach", "--methods", "dipa,bc", "--iterations", 2, "--episodes", 4, "--runs", 1,
         "--test-episodes", 3, "--epochs", 2, "--workers", 1, "--out", out / "study")
    record("study", out / "study")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
