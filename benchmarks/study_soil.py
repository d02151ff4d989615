"""The resolving soil studies: the pre-registered comparisons of docs/results-soil.md decided by
intervals over 10 runs per cell.

    python benchmarks/study_soil.py [--out-root datasets/soil-studies] [--scale 1.0] [--only NAME]

Three experiments under the out-root, one after the other (each resumable: run again after a kill and it continues):
  soil_flatten-study        DIPA, DIPA(-), BCPA, DART, BC; 10 demonstrations per iteration;
  soil_fill-study           DIPA, DIPA(-), BCPA, DART; 10 demonstrations per iteration (where the
                            learned systems first succeed at all);
  soil_fill-3demos-study    the same at the real-robot study's 3 demonstrations per iteration.
Every run: 5 iterations, 10 test episodes per iteration and 30 at the last, 10 runs per cell.
--scale < 1 shrinks runs, episodes and iterations proportionally for a quick look.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.report.document import write_report

EXPERIMENTS = {
    "soil_flatten-study": ("soil_flatten", ["dipa", "dipa-minus", "bcpa", "dart", "bc"], 10),
    "soil_fill-study": ("soil_fill", ["dipa", "dipa-minus", "bcpa", "dart"], 10),
    "soil_fill-3demos-study": ("soil_fill", ["dipa", "dipa-minus", "bcpa", "dart"], 3),
}


def experiment(name: str, out_root: Path, scale: float, workers: int | None) -> RunConfig:
    task, methods, demonstrations = EXPERIMENTS[name]
    return RunConfig(task=task, methods=methods, out=out_root / name, iterations=max(1, round(5 * scale)),
                     episodes=max(2, round(demonstrations * scale)), seeds=max(1, round(10 * scale)),
                     test_episodes=max(2, round(10 * scale)), final_test_episodes=max(2, round(30 * scale)),
                     workers=workers)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-root", type=Path, default=Path("datasets/soil-studies"))
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--workers", type=int)
    parser.add_argument("--only", choices=sorted(EXPERIMENTS))
    args = parser.parse_args()
    for name in [args.only] if args.only else EXPERIMENTS:
        config = experiment(name, args.out_root, args.scale, args.workers)
        started = time.perf_counter()
        summary = run_experiment(config, progress=lambda msg, done, total: print(f"[{name} {done}/{total}] {msg}",
                                                                               flush=True))
        wall = time.perf_counter() - started
        paths = write_report(config.out)
        print(json.dumps({"experiment": name, "wall_seconds": round(wall), "runs": summary["runs"],
                          "worker_seconds_by_step": {k: round(v) for k, v in summary["step_seconds"].items()},
                          "report": str(paths["markdown"])}, indent=2), flush=True)


if __name__ == "__main__":
    main()
