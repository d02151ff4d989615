"""Success of the soil tasks' scripted operators over seeded episodes, with and without disturbance.

    python benchmarks/soil_operator_success.py                          # 100 episodes per row
    python benchmarks/soil_operator_success.py --episodes 20 --levels 0,0.1
    python benchmarks/soil_operator_success.py --tasks soil_fill --option lift_past_carry=true

Disturbance level c: ε ~ N(0, diag((c · action limit)²)) is added to every manual action, as
``dipa collect`` does with that Σ (automatic steps stay undisturbed; without partial
automation every step is manual). Episode i resets the env with seed i and draws ε from
``numpy.random.default_rng(i)``. Prints a Markdown table: success, steps, manual steps and the
excavations per episode in soft (ρ < 65 %) and hard (ρ ≥ 65 %) soil.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = ("soil_flatten", "soil_fill")


def rows(name: str, partial_automation: bool, level: float, episodes: int, options: dict) -> str:
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.tasks import load_task
    from dipa_cli.tasks.soil_env import COMMON_STATE

    task = load_task(name, partial_automation=partial_automation, **options)
    env = task.make_env()
    limit = np.asarray(env.unwrapped.site.action_limit)
    disturbance = Disturbance((level * limit) ** 2, len(limit))
    operator = load_operator("scripted", task)
    excavations = COMMON_STATE.index("excavations")
    success, steps, manual, soft, hard = [], [], [], [], []
    for seed in range(episodes):
        ep = run_operator_episode(task, env, operator, seed=seed, disturbance=disturbance,
                                  rng=np.random.default_rng(seed), iteration=1)
        success.append(ep.success)
        steps.append(len(ep))
        manual.append(ep.manual_steps(task.manual_modes))
        (soft if env.unwrapped.density < 0.65 else hard).append(ep.state[-1, excavations])
    env.close()
    ok = np.array(success)
    return (f"| {name} | {'yes' if partial_automation else 'no'} | {level:g} | {ok.mean():.0%} | "
            f"{np.mean(steps):.0f} ± {np.std(steps):.0f} | {np.mean(manual):.0f} | "
            f"{np.mean(soft):.1f} / {np.mean(hard):.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--levels", default="0,0.05,0.1,0.2,0.3",
                        help="disturbance levels c (σ = c × action limit), comma-separated")
    parser.add_argument("--no-pa-levels", default="0,0.1", help="levels for the variants without PA")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="a task option (VALUE as JSON where it parses), repeatable")
    args = parser.parse_args()
    options = {}
    for item in args.option:
        key, _, value = item.partition("=")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value

    print("| task | PA | level c | success | steps | manual steps | excavations soft / hard |")
    print("|---|---|---|---|---|---|---|")
    for name in args.tasks.split(","):
        for partial_automation, levels in ((True, args.levels), (False, args.no_pa_levels)):
            for level in (float(v) for v in levels.split(",") if v):
                print(rows(name, partial_automation, level, args.episodes, options), flush=True)


if __name__ == "__main__":
    main()
