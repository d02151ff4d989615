"""Recorded steps/s of ``dipa collect`` vs the same operator on the env alone, in one run.

The env-only loop is ``run_operator_episode`` without a dataset (operator, disturbance and
env.step); ``collect`` adds creating the dataset, appending every episode atomically and the
final compaction. Medians of interleaved repeats.

    python benchmarks/bench_collect.py [--objects 2] [--episodes 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from dipa_cli.methods import get_method
from dipa_cli.operators.registry import load_operator
from dipa_cli.rollout.collect import CollectConfig, collect, resolve_task
from dipa_cli.rollout.episode import Disturbance, run_operator_episode
from dipa_cli.rollout.seeding import episode_seed


def env_only(task, episodes: int, cameras: tuple[str, ...] = (),
             camera_size: tuple[int, int] = (128, 128)) -> tuple[int, float]:
    """(steps, seconds) of ``collect``'s first episodes on the env alone, nothing stored;
    ``cameras`` rendered at each step as ``collect --camera`` does."""
    operator = load_operator("scripted", task)
    env = task.make_env()
    disturbance = Disturbance(None, len(task.action_names))
    steps, start = 0, time.perf_counter()
    for j in range(episodes):
        seed, rng = episode_seed(0, "collect", 1, j)
        steps += len(run_operator_episode(task, env, operator, seed=seed, disturbance=disturbance, rng=rng,
                                          iteration=1, cameras=cameras, camera_size=camera_size))
    env.close()
    return steps, time.perf_counter() - start


def with_dataset(root: Path, options: dict, episodes: int) -> tuple[int, float]:
    shutil.rmtree(root, ignore_errors=True)
    start = time.perf_counter()
    summary = collect(CollectConfig(task="pick_place", iteration=1, dataset=root, episodes=episodes,
                                    task_options=options))
    return summary.frames, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    options = {"n_objects": args.objects}
    task = resolve_task("pick_place", options, get_method("dipa"))
    with tempfile.TemporaryDirectory() as tmp:
        with_dataset(Path(tmp) / "warm", options, 1)
        env_rates, collect_rates = [], []
        for _ in range(args.repeats):
            steps, seconds = env_only(task, args.episodes)
            env_rates.append(steps / seconds)
            frames, seconds = with_dataset(Path(tmp) / "ds", options, args.episodes)
            collect_rates.append(frames / seconds)
    env_rate, collect_rate = statistics.median(env_rates), statistics.median(collect_rates)
    print(f"pick_place N={args.objects}, {args.episodes} episodes, median of {args.repeats} interleaved repeats")
    print(f"env + scripted operator only: {env_rate:8.0f} steps/s")
    print(f"dipa collect (recorded):      {collect_rate:8.0f} steps/s")
    print(f"ratio collect / env-only:     {collect_rate / env_rate:8.2f}  (target >= 0.8)")


if __name__ == "__main__":
    main()
