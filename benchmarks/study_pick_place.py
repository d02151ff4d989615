"""The resolving pick-and-place study: the paper's scale per run, enough runs per cell for the
pre-registered comparisons of docs/results-pick-place.md to be decided by intervals.

    python benchmarks/study_pick_place.py [--out datasets/pick_place-study] [--scale 1.0]

Progress goes to the terminal and to study.log in the output folder (the folder holds the
experiment record from the first line on, so a resumed study appends to the same log).

Grids, run together in one pool of workers (resumable: run again after a kill and it continues):
  1. six methods × N = 1, 3 × 10 runs;
  2. DIPA with the predicted-recorded and union-recorded Σ (the estimators dipa used before the
     paper's) × N = 1, 3 × 10 runs;
  3. DIPA, DIPA(-) and BCPA × thresholds X_L, X_M, X_S at N = 2 × 5 runs.
Every run: 5 iterations × 10 episodes at the paper's pace, 10 test episodes per iteration and 30
at the last. BC and DART run with the no-PA operator's default style, ``manual`` since it exists;
the resolving study of the docs ran the former one, now ``operator_style=pa_segments``. --scale < 1
shrinks runs, episodes and iterations proportionally for a quick look.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.report.document import write_report

ALL = ["dipa", "dipa-minus", "s-dipa-minus", "bcpa", "dart", "bc"]


def grids(out: Path, scale: float, workers: int | None) -> list[RunConfig]:
    def size(runs: int) -> dict:
        return dict(iterations=max(1, round(5 * scale)), episodes=max(2, round(10 * scale)),
                    seeds=max(1, round(runs * scale)), test_episodes=max(2, round(10 * scale)),
                    final_test_episodes=max(2, round(30 * scale)), workers=workers,
                    train={"epochs": 300, "patience": 20})

    return [
        RunConfig(task="pick_place", methods=ALL, out=out, task_grid={"n_objects": [1, 3]}, **size(10)),
        RunConfig(task="pick_place", methods=["dipa:predicted-recorded", "dipa:union-recorded"], out=out,
                  task_grid={"n_objects": [1, 3]}, **size(10)),
        RunConfig(task="pick_place", methods=["dipa", "dipa-minus", "bcpa"], out=out,
                  task_grid={"n_objects": [2], "threshold": ["xl", "xm", "xs"]}, **size(5)),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("datasets/pick_place-study"))
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    log_path = args.out / "study.log"

    def log(line: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}"
        print(line, flush=True)
        with log_path.open("a") as log_file:
            log_file.write(line + "\n")

    started = time.perf_counter()
    summary = run_experiment(grids(args.out, args.scale, args.workers),
                             progress=lambda msg, done, total: log(f"[{done}/{total}] {msg}"))
    wall = time.perf_counter() - started
    paths = write_report(args.out)
    log(json.dumps({"wall_seconds": round(wall), "runs": summary["runs"],
                    "worker_seconds_by_step": {k: round(v) for k, v in summary["step_seconds"].items()},
                    "report": str(paths["markdown"])}))


if __name__ == "__main__":
    main()
