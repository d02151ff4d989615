"""Success rate of the scripted operator, by variant and by disturbance level (docs/tasks.md).

    python benchmarks/operator_success.py                         # the tables in docs/tasks.md
    python benchmarks/operator_success.py --episodes 20 --sigma-mm 0 10 20 --pace fast
    python benchmarks/operator_success.py --episodes 50 --sigma-mm 0 2 5 10 --operator-style manual

Episodes go through ``run_operator_episode`` as in collection: env seed i, disturbance
ε ~ N(0, diag(σ², σ², σ², σ_θ²)) on manual actions (without partial automation every step is
manual), drawn from ``default_rng([i, 1])``. σ is given in mm and converted with the tasks' unit
(1 position unit = 1 cm). The first table of disturbances leaves Δθ undisturbed (σ_θ = 0); the
second disturbs it in proportion, σ_θ = σ · THETA_PER_CM, the ratio of the automatic actions'
Δθ (1 rad) to their ΔX (5 cm). Both draw the same standard normals, so the position
disturbances of the two tables are the same, episode for episode.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

THETA_PER_CM = 1.0 / 5.0
"""σ_θ in rad per cm of σ: |Δθ| / |ΔX| of the automatic actions (1 rad, 5 cm)."""


@functools.cache
def success_rate(name: str, options: tuple, episodes: int, sigma_mm: float,
                 sigma_theta: float) -> tuple[float, float]:
    """(success fraction, mean steps) over env seeds 0..episodes-1; ``options`` as sorted items."""
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.tasks import load_task

    task = load_task(name, **dict(options))
    env, operator = task.make_env(), load_operator("scripted", task)
    sigma = sigma_mm / 10
    variances = [sigma**2 if n in ("delta.x", "delta.y", "delta.z") else sigma_theta**2 if n == "delta.theta"
                 else 0.0 for n in task.action_names]
    disturbance = Disturbance(variances, len(variances))
    results = [run_operator_episode(task, env, operator, seed=i, disturbance=disturbance,
                                    rng=np.random.default_rng([i, 1]), iteration=1)
               for i in range(episodes)]
    env.close()
    return np.mean([e.success for e in results]), np.mean([len(e) for e in results])


def options_key(**options) -> tuple:
    return tuple(sorted(options.items()))


def disturbed_table(title: str, variants: list, args, theta_per_cm: float) -> None:
    print(f"\n{title}, X_L, {args.episodes} episodes: success % (mean steps)\n")
    print("| variant | " + " | ".join(f"σ = {s:g} mm" for s in args.sigma_mm) + " |")
    print("|---" * (len(args.sigma_mm) + 1) + "|")
    for label, name, options in variants:
        cells = []
        for sigma_mm in args.sigma_mm:
            rate, steps = success_rate(name, options, args.episodes, sigma_mm, sigma_mm / 10 * theta_per_cm)
            cells.append(f"{100 * rate:.0f} ({steps:.0f})")
        print(f"| {label} | {' | '.join(cells)} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--sigma-mm", type=float, nargs="+", default=[0, 2, 5, 10, 20])
    parser.add_argument("--pace", choices=["paper", "fast"], default="paper",
                        help="pick_place's pace: how fast the scripted operator moves by hand")
    parser.add_argument("--operator-style", nargs="+", choices=["manual", "pa_segments"],
                        default=["manual", "pa_segments"],
                        help="pick_place without PA: how the scripted operator drives (rows for each)")
    args = parser.parse_args()
    started = time.perf_counter()

    print(f"pick_place pace {args.pace}\n")
    print(f"Undisturbed, with PA, {args.episodes} episodes: success % (mean steps)\n")
    print("| variant | X_L | X_M | X_S |\n|---|---|---|---|")
    for n in (1, 2, 3):
        cells = []
        for threshold in ("xl", "xm", "xs"):
            rate, steps = success_rate("pick_place", options_key(n_objects=n, threshold=threshold, pace=args.pace,
                                                                 partial_automation=True), args.episodes, 0, 0)
            cells.append(f"{100 * rate:.0f} ({steps:.0f})")
        print(f"| pick_place N={n} | {' | '.join(cells)} |", flush=True)

    pick_place = [(f"pick_place N={n} PA", "pick_place",
                   options_key(n_objects=n, threshold="xl", pace=args.pace, partial_automation=True))
                  for n in (1, 2, 3)]
    pick_place += [(f"pick_place N={n} no PA, {style}", "pick_place",
                    options_key(n_objects=n, threshold="xl", pace=args.pace, partial_automation=False,
                                operator_style=style))
                   for style in args.operator_style for n in (1, 2, 3)]
    reach = [(f"reach {'PA' if pa else 'no PA'}", "reach", options_key(partial_automation=pa)) for pa in (True, False)]
    disturbed_table("Disturbed on ΔX, ΔY, ΔZ (σ per step)", pick_place + reach, args, 0.0)
    disturbed_table(f"Disturbed on ΔX, ΔY, ΔZ and Δθ (σ per step, σ_θ = {THETA_PER_CM:g} rad per cm of σ)",
                    pick_place, args, THETA_PER_CM)
    print(f"\n{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
