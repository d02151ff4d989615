"""Recorded steps/s of ``dipa collect --camera overview`` vs the same operator on the env with
the same camera rendered and nothing stored, in one run.

The floor is ``run_operator_episode`` with the camera rendered at each step (operator,
disturbance, env.step, the offscreen render); ``collect`` adds creating the dataset, encoding
the frames into AV1 video with LeRobot's encoder, their statistics, and appending every
episode atomically. Both run after a warm-up collection (LeRobot's import, the encoder's
start). Medians of interleaved repeats.

    MUJOCO_GL=egl python benchmarks/bench_camera.py [--objects 1] [--episodes 10] [--size 128x128] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from dipa_cli.methods import get_method
from dipa_cli.rollout.collect import CollectConfig, collect, resolve_task

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_collect import env_only  # noqa: E402

CAMERA = "overview"


def with_dataset(root: Path, options: dict, episodes: int, size: tuple[int, int]) -> tuple[int, float]:
    shutil.rmtree(root, ignore_errors=True)
    start = time.perf_counter()
    summary = collect(CollectConfig(task="pick_place", iteration=1, dataset=root, episodes=episodes,
                                    task_options=options, cameras=(CAMERA,), camera_size=size))
    return summary.frames, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--size", default="128x128", help="camera frames, WxH")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    options = {"n_objects": args.objects}
    task = resolve_task("pick_place", options, get_method("dipa"))
    with tempfile.TemporaryDirectory() as tmp:
        with_dataset(Path(tmp) / "warm", options, 1, size)
        floor_rates, collect_rates = [], []
        for _ in range(args.repeats):
            steps, seconds = env_only(task, args.episodes, (CAMERA,), size)
            floor_rates.append(steps / seconds)
            frames, seconds = with_dataset(Path(tmp) / "ds", options, args.episodes, size)
            collect_rates.append(frames / seconds)
    floor, rate = statistics.median(floor_rates), statistics.median(collect_rates)
    print(f"pick_place N={args.objects}, camera {CAMERA} at {size[0]}x{size[1]}, {args.episodes} episodes, "
          f"median of {args.repeats} interleaved repeats")
    print(f"env + operator + render only:  {floor:8.0f} steps/s   (each repeat: {[round(r) for r in floor_rates]})")
    print(f"dipa collect --camera:         {rate:8.0f} steps/s   (each repeat: {[round(r) for r in collect_rates]})")
    print(f"ratio collect / env + render:  {rate / floor:8.2f}  (target >= 0.8)")


if __name__ == "__main__":
    main()
