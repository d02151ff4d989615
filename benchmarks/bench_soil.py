"""Control steps/s of the soil tasks, and the share of each step spent in the soil model.

    python benchmarks/bench_soil.py
    python benchmarks/bench_soil.py --repeats 7 --episodes 3

For each task a few undisturbed scripted-operator episodes are recorded once. The env, made by
``task.make_env()`` as collection makes it (the registered wrappers included), then replays
their executed actions open loop: the same trajectories every repeat. ``SoilModel.step`` is
timed inside those steps; its total over the replay's is the soil model's share (the rest is
MuJoCo, the heightfield upload to ``model.hfield_data``, the observation and the wrappers).
Full operator episodes (operator and env together) are timed too. Everything runs in one
thread; figures are medians over the repeats.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import statistics
import time

import numpy as np

TASKS = ("soil_flatten", "soil_fill")
TARGET = 500


def operator_episodes(task, env, episodes: int) -> tuple[list[tuple[int, np.ndarray]], float]:
    """(seed, executed actions) of ``episodes`` undisturbed scripted episodes, and their steps/s."""
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode

    operator = load_operator("scripted", task)
    none = Disturbance(None, len(task.action_names))
    recorded, steps, started = [], 0, time.perf_counter()
    for seed in range(episodes):
        ep = run_operator_episode(task, env, operator, seed=seed, disturbance=none,
                                  rng=np.random.default_rng(seed), iteration=1)
        recorded.append((seed, ep.executed_action))
        steps += len(ep)
    return recorded, steps / (time.perf_counter() - started)


def replay(env, episodes) -> tuple[float, float]:
    """(env steps/s, share of the step time in ``SoilModel.step``) of one open-loop replay."""
    soil = env.unwrapped.soil
    model_step = type(soil).step
    in_soil = 0.0

    def timed_step(*pose):
        nonlocal in_soil
        started = time.perf_counter()
        model_step(soil, *pose)
        in_soil += time.perf_counter() - started

    soil.step = timed_step
    steps, elapsed = 0, 0.0
    try:
        for seed, actions in episodes:
            env.reset(seed=seed)
            started = time.perf_counter()
            for a in actions:
                env.step(a)
            elapsed += time.perf_counter() - started
            steps += len(actions)
    finally:
        del soil.step
    return steps / elapsed, in_soil / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=3, help="recorded episodes per task")
    args = parser.parse_args()

    from dipa_cli.tasks import load_task

    print(f"{'task':<14} {'env steps/s':>12} {'soil share':>11} {'soil µs/step':>13} {'with operator':>14}")
    for name in TASKS:
        task = load_task(name)
        env = task.make_env()
        rates, shares, with_operator = [], [], []
        episodes, _ = operator_episodes(task, env, args.episodes)
        for _ in range(args.repeats):
            rate, share = replay(env, episodes)
            rates.append(rate)
            shares.append(share)
            with_operator.append(operator_episodes(task, env, args.episodes)[1])
        rate, share = statistics.median(rates), statistics.median(shares)
        flag = "" if rate >= TARGET else f"  (below the {TARGET} steps/s target)"
        print(f"{name:<14} {rate:>12.0f} {share:>10.0%} {share / rate * 1e6:>13.0f} "
              f"{statistics.median(with_operator):>14.0f}{flag}")
        env.close()


if __name__ == "__main__":
    main()
