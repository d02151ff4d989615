"""Does the evaluation's stall rule change any outcome? Re-evaluate stored runs without it.

    python benchmarks/stall_check.py datasets/pick_place-study [--iteration 5] [--runs '*_bc_*']

For every run folder of the experiment that has an evaluation of ``--iteration`` made with the
stall rule, evaluate the same policies on the same test seeds with ``stall_steps=0`` and compare
episode by episode: success, and the first wrong switch. The re-evaluations run on copies of the
run folders in a temporary directory, so the experiment stays as its report expects it.
Prints how many episodes the rule ended early, how many test steps it saved, and every episode
whose outcome differs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from dipa_cli.artifacts import evaluations_dir
from dipa_cli.rollout.evaluate import EvaluateConfig, evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("experiment", type=Path)
    parser.add_argument("--iteration", type=int, default=5)
    parser.add_argument("--workers", type=int)
    parser.add_argument("--runs", default="*", help="only the run folders whose names match this pattern")
    args = parser.parse_args()

    label = f"iter-{args.iteration:03d}"
    episodes = stalled = differ = steps_with = steps_without = 0
    runs = sorted(p for p in args.experiment.glob(args.runs) if (evaluations_dir(p) / label / "metrics.json").exists())
    with tempfile.TemporaryDirectory() as tmp:
        for run in runs:
            with_rule = json.loads((evaluations_dir(run) / label / "metrics.json").read_text())
            if not with_rule.get("stall_steps"):
                continue
            copy = Path(tmp) / run.name
            shutil.copytree(run, copy)
            without = evaluate(EvaluateConfig(
                dataset=copy, iteration=args.iteration,
                episodes=with_rule["episodes"] // len(with_rule["training_seeds"]),
                seed=with_rule["test_seed"], constrained=with_rule["constrained_decoding"], stall_steps=0,
                workers=args.workers, name=f"{label}_no-stall"))
            shutil.rmtree(copy)
            for a, b in zip(with_rule["per_episode"], without["per_episode"], strict=True):
                assert (a["training_seed"], a["env_seed"]) == (b["training_seed"], b["env_seed"])
                episodes += 1
                stalled += a["stalled"]
                steps_with += a["steps"]
                steps_without += b["steps"]
                if a["success"] != b["success"] or a["first_wrong_switch"] != b["first_wrong_switch"]:
                    differ += 1
                    print(f"{run.name} episode {a['episode']}: with the rule {a['success']} "
                          f"{a['first_wrong_switch']}, without {b['success']} {b['first_wrong_switch']}")
    print(f"{episodes} test episodes: {stalled} ended early by the stall rule, {differ} with a different outcome; "
          f"test steps {steps_with} with the rule, {steps_without} without "
          f"({1 - steps_with / steps_without:.0%} saved)")


if __name__ == "__main__":
    main()
