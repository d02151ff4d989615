"""The paper's pick-and-place study at its scale, with wall time, then the report.

    python benchmarks/study_pick_place.py [--out datasets/pick_place-study] [--scale 1.0]

Grids, run together in one pool of workers (resumable: run again after a kill and it continues):
  1. six methods × N = 1, 2, 3 × 3 seeds, 5 iterations × 10 episodes, 10 test episodes;
  2. the X_M / X_S threshold runs at N = 2 (X_L is in grid 1);
  3. DIPA at N = 3 with the predicted-recorded, union-recorded and demonstrated Σ masks (its
     default, the paper's predicted-manual, is in grid 1), and every DIPA variant at N = 3 also
     evaluated with free (unconstrained) mode decoding.
--scale < 1 shrinks episodes, iterations and seeds proportionally for a quick look.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.report.document import write_report

ALL = ["dipa", "dipa-minus", "s-dipa-minus", "bcpa", "dart", "bc"]
DIPA_VARIANTS = ["dipa", "dipa:predicted-recorded", "dipa:union-recorded", "dipa:demonstrated"]


def grids(out: Path, scale: float, workers: int | None) -> list[RunConfig]:
    size = dict(iterations=max(1, round(5 * scale)), episodes=max(2, round(10 * scale)),
                seeds=max(1, round(3 * scale)), test_episodes=max(2, round(10 * scale)), workers=workers,
                train={"epochs": 300, "patience": 20})
    return [
        RunConfig(task="pick_place", methods=ALL, out=out, task_grid={"n_objects": [1, 2, 3]}, **size),
        RunConfig(task="pick_place", methods=ALL, out=out, task_grid={"n_objects": [2], "threshold": ["xm", "xs"]},
                  **size),
        RunConfig(task="pick_place", methods=DIPA_VARIANTS, out=out, task_grid={"n_objects": [3]},
                  decodings=["constrained", "free"], **size),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("datasets/pick_place-study"))
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    started = time.perf_counter()
    summary = run_experiment(grids(args.out, args.scale, args.workers),
                             progress=lambda msg, done, total: print(f"[{done}/{total}] {msg}", flush=True))
    wall = time.perf_counter() - started
    paths = write_report(args.out)
    print(json.dumps({"wall_seconds": round(wall), "runs": summary["runs"],
                      "worker_seconds_by_step": {k: round(v) for k, v in summary["step_seconds"].items()},
                      "report": str(paths["markdown"])}, indent=2))


if __name__ == "__main__":
    main()
