"""Success rate of the scripted operator, by variant and by disturbance level (docs/tasks.md).

    python benchmarks/operator_success.py                         # the tables in docs/tasks.md
    python benchmarks/operator_success.py --episodes 20 --sigma-mm 0 10 20

Episodes go through ``run_operator_episode`` as in collection: env seed i, disturbance
ε ~ N(0, σ²·I) on the position dimensions of manual actions (θ undisturbed; without partial
automation every step is manual), drawn from ``default_rng([i, 1])``. σ is given in mm and
converted with the tasks' unit (1 position unit = 1 cm).
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


@functools.cache
def success_rate(name: str, options: tuple, episodes: int, sigma_mm: float) -> tuple[float, float]:
    """(success fraction, mean steps) over env seeds 0..episodes-1; ``options`` as sorted items."""
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.tasks import load_task

    task = load_task(name, **dict(options))
    env, operator = task.make_env(), load_operator("scripted", task)
    sigma = sigma_mm / 10
    variances = [sigma**2 if n in ("delta.x", "delta.y", "delta.z") else 0.0 for n in task.action_names]
    disturbance = Disturbance(variances, len(variances))
    results = [run_operator_episode(task, env, operator, seed=i, disturbance=disturbance,
                                    rng=np.random.default_rng([i, 1]), iteration=1)
               for i in range(episodes)]
    env.close()
    return np.mean([e.success for e in results]), np.mean([len(e) for e in results])


def options_key(**options) -> tuple:
    return tuple(sorted(options.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--sigma-mm", type=float, nargs="+", default=[0, 2, 5, 10, 20])
    args = parser.parse_args()
    started = time.perf_counter()

    print(f"Undisturbed, with PA, {args.episodes} episodes: success % (mean steps)\n")
    print("| variant | X_L | X_M | X_S |\n|---|---|---|---|")
    for n in (1, 2, 3):
        cells = []
        for threshold in ("xl", "xm", "xs"):
            rate, steps = success_rate("pick_place", options_key(n_objects=n, threshold=threshold,
                                                                 partial_automation=True), args.episodes, 0)
            cells.append(f"{100 * rate:.0f} ({steps:.0f})")
        print(f"| pick_place N={n} | {' | '.join(cells)} |", flush=True)

    print(f"\nDisturbed (σ per step on ΔX, ΔY, ΔZ), X_L, {args.episodes} episodes: "
          "success % (mean steps)\n")
    print("| variant | " + " | ".join(f"σ = {s:g} mm" for s in args.sigma_mm) + " |")
    print("|---" * (len(args.sigma_mm) + 1) + "|")
    variants = [(f"pick_place N={n}", "pick_place",
                 options_key(n_objects=n, threshold="xl", partial_automation=pa), pa)
                for pa in (True, False) for n in (1, 2, 3)]
    variants += [("reach", "reach", options_key(partial_automation=pa), pa) for pa in (True, False)]
    for label, name, options, pa in variants:
        cells = []
        for sigma_mm in args.sigma_mm:
            rate, steps = success_rate(name, options, args.episodes, sigma_mm)
            cells.append(f"{100 * rate:.0f} ({steps:.0f})")
        print(f"| {label} {'PA' if pa else 'no PA'} | {' | '.join(cells)} |", flush=True)
    print(f"\n{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
