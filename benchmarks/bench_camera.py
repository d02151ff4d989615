"""Recorded steps/s of ``dipa collect --camera overview`` vs the same operator on the env with
the same camera rendered and nothing stored, in one run, for each camera codec.

The floor is ``run_operator_episode`` with the camera rendered at each step (operator,
disturbance, env.step, the offscreen render); ``collect`` adds creating the dataset, encoding
the frames with LeRobot's encoder settings for the codec (in a process beside the collecting
loop), their statistics, and appending every episode atomically. Both run after a warm-up
collection (LeRobot's import). Medians of interleaved repeats; the encoder's CPU time per
frame is printed too, since on a machine of few cores it is what the ratio depends on.

    MUJOCO_GL=egl python benchmarks/bench_camera.py [--objects 1] [--episodes 10] [--size 128x128] [--repeats 3]
        [--codecs libsvtav1,h264]
"""

from __future__ import annotations

import argparse
import resource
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


def with_dataset(root: Path, options: dict, episodes: int, size: tuple[int, int],
                 codec: str) -> tuple[int, float, float]:
    """(frames, seconds, CPU seconds of the encoding processes) of one collection."""
    shutil.rmtree(root, ignore_errors=True)
    children = _children_cpu()
    start = time.perf_counter()
    summary = collect(CollectConfig(task="pick_place", iteration=1, dataset=root, episodes=episodes,
                                    task_options=options, cameras=(CAMERA,), camera_size=size, camera_codec=codec))
    return summary.frames, time.perf_counter() - start, _children_cpu() - children


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--size", default="128x128", help="camera frames, WxH")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--codecs", default="libsvtav1,h264", help="camera codecs to measure, comma-separated")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    codecs = args.codecs.split(",")
    options = {"n_objects": args.objects}
    task = resolve_task("pick_place", options, get_method("dipa"))
    with tempfile.TemporaryDirectory() as tmp:
        with_dataset(Path(tmp) / "warm", options, 1, size, codecs[0])
        floor_rates, collect_rates = [], {codec: [] for codec in codecs}
        encoder_ms = {codec: [] for codec in codecs}
        for _ in range(args.repeats):
            steps, seconds = env_only(task, args.episodes, (CAMERA,), size)
            floor_rates.append(steps / seconds)
            for codec in codecs:
                frames, seconds, encoder_cpu = with_dataset(Path(tmp) / "ds", options, args.episodes, size, codec)
                collect_rates[codec].append(frames / seconds)
                encoder_ms[codec].append(1000 * encoder_cpu / frames)
    floor = statistics.median(floor_rates)
    print(f"pick_place N={args.objects}, camera {CAMERA} at {size[0]}x{size[1]}, {args.episodes} episodes, "
          f"median of {args.repeats} interleaved repeats")
    print(f"env + operator + render only:  {floor:8.0f} steps/s   (each repeat: {[round(r) for r in floor_rates]})")
    for codec in codecs:
        rate = statistics.median(collect_rates[codec])
        print(f"dipa collect --camera-codec {codec:9s} {rate:6.0f} steps/s   (each repeat: "
              f"{[round(r) for r in collect_rates[codec]]}); "
              f"encoder CPU {statistics.median(encoder_ms[codec]):.2f} ms/frame")
        print(f"  ratio collect / env + render:  {rate / floor:6.2f}  (target >= 0.8)")


if __name__ == "__main__":
    main()
