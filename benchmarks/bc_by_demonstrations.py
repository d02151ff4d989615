"""BC at N = 1 with the scripted operator driving by hand: test success against the number of
undisturbed demonstrations it learns from.

    python benchmarks/bc_by_demonstrations.py [--out datasets/bc-by-demonstrations]
        [--demonstrations 10,50,100,200] [--seeds 5] [--test-episodes 30] [--operator-heights varied]

BC's data at iteration k of Alg. 1 are the k·E undisturbed demonstrations of iterations 1..k, so
one iteration of E·k demonstrations trains the same policy on as many. Each E is one experiment
(``dipa run``: BC, pick-and-place N = 1, the paper's pace, ``operator_style=manual`` with the
``--operator-heights`` given, ``fixed`` by default; one iteration of E episodes; the studies'
training, 300 epochs, patience 20) under ``--out``, each resumable; its report is written
beside it. Prints, per E: runs, test successes of test episodes, the mean success over runs and
its interval (the reports' two-stage bootstrap), and how many failed episodes stalled.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.report.document import write_report
from dipa_cli.report.intervals import interval
from dipa_cli.report.results import load_results


def experiment(out: Path, demonstrations: int, seeds: int, test_episodes: int, heights: str,
               workers: int | None) -> RunConfig:
    grid = {"n_objects": [1], "operator_style": ["manual"]} | ({} if heights == "fixed" else
                                                                {"operator_heights": [heights]})
    return RunConfig(task="pick_place", methods=["bc"], out=out / f"demonstrations-{demonstrations}",
                     iterations=1, episodes=demonstrations, seeds=seeds, test_episodes=test_episodes,
                     task_grid=grid, workers=workers, train={"epochs": 300, "patience": 20})


def outcomes(folder: Path) -> list[list[dict]]:
    """Per run of the experiment, its test episodes of iteration 1."""
    runs, _ = load_results(folder)
    return [run.evaluations["iter-001"]["per_episode"] for run in runs if "iter-001" in run.evaluations]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("datasets/bc-by-demonstrations"))
    parser.add_argument("--demonstrations", default="10,50,100,200")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--test-episodes", type=int, default=30)
    parser.add_argument("--operator-heights", choices=["fixed", "varied"], default="fixed")
    parser.add_argument("--workers", type=int)
    args = parser.parse_args()
    counts = [int(n) for n in args.demonstrations.split(",")]

    rows = []
    for n in counts:
        config = experiment(args.out, n, args.seeds, args.test_episodes, args.operator_heights, args.workers)
        summary = run_experiment(config, progress=lambda msg, done, total: print(f"[E={n} {done}/{total}] {msg}",
                                                                               flush=True))
        write_report(config.out)
        runs = outcomes(config.out)
        success = interval([[float(e["success"]) for e in run] for run in runs])
        episodes = [e for run in runs for e in run]
        failed = [e for e in episodes if not e["success"]]
        rows.append((n, len(runs), sum(e["success"] for e in episodes), len(episodes), success,
                     sum(e["stalled"] for e in failed), len(failed), round(summary["step_seconds"].get("train", 0))))
    print("\n| demonstrations | runs | successes | success, % [95 % interval] | failures that stalled | "
          "train, worker s |")
    print("|---|---|---|---|---|---|")
    for n, runs, successes, episodes, success, stalled, failed, train in rows:
        print(f"| {n} | {runs} | {successes} / {episodes} | {100 * success.mean:.0f} [{100 * success.low:.0f}, "
              f"{100 * success.high:.0f}] | {stalled} / {failed} | {train} |")


if __name__ == "__main__":
    main()
