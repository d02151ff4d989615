"""Per-run and per-episode test outcomes of an experiment, as CSV, so that anyone can recompute
the report's intervals from the committed values.

    python benchmarks/per_run_values.py EXPERIMENT OUT_FOLDER

Writes OUT_FOLDER/per-run-success.csv (method, operator style, seed, iteration, test episodes,
successes, stalled) and OUT_FOLDER/per-episode-final.csv (every test episode of each run's last
evaluated iteration: seed, episode, env seed, success, steps, stalled). Read from what
``dipa run`` stored, through ``report.results.load_results``.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path


def main() -> None:
    from dipa_cli.report.results import load_results

    experiment, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    runs, _ = load_results(experiment)
    with open(out / "per-run-success.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "n_objects", "operator_style", "seed", "iteration", "test_episodes", "successes",
                         "stalled"])
        for run in runs:
            for name, metrics in sorted(run.evaluations.items()):
                if not name.startswith("iter-") or "_" in name:
                    continue
                episodes = metrics["per_episode"]
                writer.writerow([run.label, run.task_config.get("n_objects"), run.task_config.get("operator_style", ""),
                                 run.seed, metrics["iteration"], len(episodes), sum(e["success"] for e in episodes),
                                 sum(bool(e.get("stalled")) for e in episodes)])
    with open(out / "per-episode-final.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "seed", "iteration", "episode", "env_seed", "success", "steps", "stalled"])
        for run in runs:
            last = max((m for n, m in run.evaluations.items() if n.startswith("iter-") and "_" not in n),
                       key=lambda m: m["iteration"])
            for e in last["per_episode"]:
                writer.writerow([run.label, run.seed, last["iteration"], e["episode"], e["env_seed"], int(e["success"]),
                                 e["steps"], int(bool(e.get("stalled")))])


if __name__ == "__main__":
    main()
