"""Episode lengths and the largest change of the label between two steps of the scripted
pick_place operator without partial automation, by operator style (docs/tasks.md).

    python benchmarks/operator_label_changes.py --episodes 50

Undisturbed episodes, env seeds 0..episodes-1, through ``run_operator_episode`` as in collection.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.tasks import load_task

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--pace", choices=["paper", "fast"], default="paper")
    args = parser.parse_args()
    print("| style | N | success | steps min / mean / max | largest label change (any axis) |\n|---|---|---|---|---|")
    for style in ("manual", "pa_segments"):
        for n in (1, 2, 3):
            task = load_task("pick_place", n_objects=n, partial_automation=False, operator_style=style, pace=args.pace)
            env, operator = task.make_env(), load_operator("scripted", task)
            episodes = [run_operator_episode(task, env, operator, seed=i, disturbance=Disturbance([0.0] * 4, 4),
                                             rng=np.random.default_rng([i, 1]), iteration=1)
                        for i in range(args.episodes)]
            env.close()
            lengths = [len(e) for e in episodes]
            change = max(float(np.abs(np.diff(e.action, axis=0)).max()) for e in episodes)
            print(f"| {style} | {n} | {sum(e.success for e in episodes)}/{len(episodes)} | {min(lengths)} / "
                  f"{np.mean(lengths):.0f} / {max(lengths)} | {change:.3g} |", flush=True)


if __name__ == "__main__":
    main()
