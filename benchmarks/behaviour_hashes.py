"""Hashes of what dipa writes, to show that a refactor leaves the bytes unchanged.

Runs collections (pick_place N=1..3 with and without partial automation, reach, soil_fill, a
takeover method, a camera collect), one `dipa train`, one `update-disturbance` and one
`evaluate` into a scratch folder, and prints one sha256 per artifact. Fields that record when
and where a file was written (``created``, ``host``, timings) are left out of the hash.
Run it from two checkouts on one machine and compare the output:

    PYTHONPATH=$PWD python benchmarks/behaviour_hashes.py /tmp/hashes-work > hashes.txt
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

VOLATILE = {"created", "host", "duration_s", "timing", "elapsed_s", "wall_s", "started", "finished",
            "provenance", "hostname", "seconds", "dataset"}
SET_ID = re.compile(r"set-[0-9a-f]{16}")
"""A checkpoint set's random folder name (``set-<16 hex>``): named, not hashed."""


def _strip(value):
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def _file_hash(path: Path) -> str:
    if path.suffix == ".json":
        data = SET_ID.sub("set-X", json.dumps(_strip(json.loads(path.read_bytes())), sort_keys=True)).encode()
    else:
        data = path.read_bytes()
    return hashlib.sha256(data).hexdigest()[:16]


def _tree_hash(root: Path, under: str) -> str:
    digest = hashlib.sha256()
    for path in sorted((root / under).rglob("*")):
        rel = SET_ID.sub("set-X", path.relative_to(root).as_posix())
        if not path.is_file() or rel.endswith((".lock", "manifest.json", "current.json")) or "timing" in path.name:
            continue
        digest.update(f"{rel} {_file_hash(path)}\n".encode())
    return digest.hexdigest()[:16]


def dipa(*args: str) -> None:
    if args[0] == "collect":  # one commit per collection: commits by wall time aggregate statistics
        args = (*args, "--commit-every", "1000000")  # in another order, which moves their last bits
    subprocess.run([sys.executable, "-m", "dipa_cli", *args], check=True, stdout=subprocess.DEVNULL)


def main(work: Path) -> None:
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    collects = {
        "pick_place-n1-dipa": ["--task", "pick_place", "--objects", "1", "--method", "dipa"],
        "pick_place-n2-dipa": ["--task", "pick_place", "--objects", "2", "--method", "dipa"],
        "pick_place-n3-dipa": ["--task", "pick_place", "--objects", "3", "--method", "dipa"],
        "pick_place-n1-bc": ["--task", "pick_place", "--objects", "1", "--method", "bc"],
        "pick_place-n2-dart": ["--task", "pick_place", "--objects", "2", "--method", "dart"],
        "pick_place-n3-bc": ["--task", "pick_place", "--objects", "3", "--method", "bc"],
        "reach-dipa": ["--task", "reach", "--method", "dipa"],
        "soil_fill-dipa": ["--task", "soil_fill", "--method", "dipa"],
        "reach-camera": ["--task", "reach", "--method", "dipa", "--camera", "overview", "--camera-size", "32x32",
                         "--camera-codec", "h264"],
    }
    for name, options in collects.items():
        dipa("collect", *options, "--iter", "1", "--episodes", "3", "--seed", "7", "--dataset", str(work / name))
        print(f"dataset {name} {_tree_hash(work / name, 'data')} {_tree_hash(work / name, 'meta')} "
              f"{_tree_hash(work / name, 'videos') if (work / name / 'videos').exists() else '-'}")

    ds = str(work / "reach-dipa")
    dipa("train", "--dataset", ds, "--iter", "1", "--seeds", "1", "--epochs", "5", "--device", "cpu")
    print(f"checkpoint reach-dipa {_tree_hash(work / 'reach-dipa', 'dipa/policies')}")
    dipa("update-disturbance", "--dataset", ds, "--iter", "1")
    sidecar = json.loads((work / "reach-dipa" / "meta" / "dipa.json").read_bytes())
    print(f"sigma reach-dipa {hashlib.sha256(json.dumps(_strip(sidecar['sigma_history'])).encode()).hexdigest()[:16]}")
    dipa("evaluate", "--dataset", ds, "--iter", "1", "--test-episodes", "3", "--workers", "1", "--name", "h")
    evaluation = work / "reach-dipa" / "dipa" / "evaluations" / "h"
    for name in ("metrics.json", "rollouts.parquet"):
        print(f"evaluation {name} {_file_hash(evaluation / name)}")

    # a takeover method: iteration 2 is driven by the learned system, the operator takes over
    # (hg-dipa injects no disturbance: no Σ update between the iterations)
    dipa("collect", "--task", "reach", "--method", "hg-dipa", "--iter", "1", "--episodes", "3", "--seed", "7",
         "--dataset", str(work / "reach-hg"))
    dipa("train", "--dataset", str(work / "reach-hg"), "--iter", "1", "--seeds", "1", "--epochs", "5",
         "--device", "cpu")
    dipa("collect", "--task", "reach", "--method", "hg-dipa", "--iter", "2", "--episodes", "3", "--seed", "7",
         "--dataset", str(work / "reach-hg"))
    print(f"dataset reach-hg {_tree_hash(work / 'reach-hg', 'data')} {_tree_hash(work / 'reach-hg', 'meta')}")


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    main(Path(sys.argv[1]))
