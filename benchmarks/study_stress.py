"""The pick-and-place stress study: fewer demonstrations per iteration, so that the learned
systems are still learning at k = 2–3, and DIPA with each o^R decoding of its Σ.

    python benchmarks/study_stress.py [--out datasets/pick_place-stress] [--scale 1.0]

Pre-registered in docs/results-stress.md and, machine-readably, in
docs/results/stress/preregistration.json, which `run_experiment` compares the grids with at
every start (the differences go to protocol.json and the report) and whose comparisons the
report decides. Progress goes to the terminal and to study.log in the output folder; run it
again after a kill and it continues.

Grids, run together in one pool of workers:
  1. DIPA with the o^R decodings demonstrated-previous (the default), own-previous and free,
     DIPA(-), S-DIPA(-) and BCPA at N = 3, X_L × 20 runs;
  2. BC and DART (the scripted operator driving by hand) at N = 1 × 20 runs.
Every run: 5 iterations × 5 episodes at the paper's pace, 10 test episodes per iteration and 30
at the last. --scale < 1 shrinks runs and episodes for a quick look (and then differs from
the pre-registration, which the protocol record says).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dipa_cli.loop.run import RunConfig
from study_log import run_logged

PREREGISTRATION = Path(__file__).resolve().parent.parent / "docs" / "results" / "stress" / "preregistration.json"
PA_METHODS = ["dipa", "dipa:own-previous", "dipa:free", "dipa-minus", "s-dipa-minus", "bcpa"]


def grids(out: Path, scale: float, workers: int | None) -> list[RunConfig]:
    size = dict(iterations=5, episodes=max(2, round(5 * scale)), seeds=max(1, round(20 * scale)),
                test_episodes=max(2, round(10 * scale)), final_test_episodes=max(2, round(30 * scale)),
                workers=workers, train={"epochs": 300, "patience": 20})
    return [
        RunConfig(task="pick_place", methods=PA_METHODS, out=out, task_grid={"n_objects": [3], "threshold": ["xl"]},
                  **size),
        RunConfig(task="pick_place", methods=["bc", "dart"], out=out,
                  task_grid={"n_objects": [1], "operator_style": ["manual"]}, **size),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("datasets/pick_place-stress"))
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    run_logged(grids(args.out, args.scale, args.workers), args.out, preregistered=PREREGISTRATION)


if __name__ == "__main__":
    main()
