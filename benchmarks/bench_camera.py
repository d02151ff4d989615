"""Recorded steps/s of ``dipa collect --camera overview`` vs the same operator on the env with
the same camera rendered and nothing stored, in one run, for each camera codec.

The floor is ``run_operator_episode`` with the camera rendered at each step (operator,
disturbance, env.step, the offscreen render); ``collect`` adds creating the dataset, encoding
the frames with LeRobot's encoder settings for the codec (in a process beside the collecting
loop), their statistics, and appending every episode atomically. Both run after a warm-up
collection (LeRobot's import). Medians of interleaved repeats; the encoder's CPU time per
frame is printed too, since on a machine of few cores it is what the ratio depends on.

Then where the time goes: one more run of each, with a timer on each part of the loop (wall
time in the collecting process per frame: env step, render, the frames stacked at an episode's
end, handing them to the encoding process, the operator and the rest of the loop, waiting for
the encoder at a commit, the commit itself — parquet, metadata, video files —, creating and
compacting the dataset), the CPU time of both processes per frame, and the encoding process's
CPU split into encoding and statistics (the same frames encoded again in this process). With no
core to spare the ratio is about the floor's CPU time over collect's (both processes'); with a
core free for the encoder, about the floor's over the collecting process's: both printed, since
they depend less on what else runs than the wall time does. The load average is printed before
and after: the ratio is only comparable with one measured as loaded.

    MUJOCO_GL=egl python benchmarks/bench_camera.py [--objects 1] [--episodes 10] [--size 128x128] [--repeats 3]
        [--codecs libsvtav1,h264]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dipa_cli.dataset import DipaDataset, stats
from dipa_cli.dataset.encoder_process import VideoFile
from dipa_cli.dataset.video import encoder_settings
from dipa_cli.methods import get_method
from dipa_cli.rollout import collect as collect_module
from dipa_cli.rollout import episode as episode_module
from dipa_cli.rollout.collect import CameraStreams, CollectConfig, collect, resolve_task

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_collect  # noqa: E402
from bench_collect import env_only  # noqa: E402

CAMERA = "overview"


def with_dataset(root: Path, options: dict, episodes: int, size: tuple[int, int],
                 codec: str) -> tuple[int, float, float, float]:
    """(frames, seconds, CPU seconds of this process and of the encoding processes) of one collection."""
    shutil.rmtree(root, ignore_errors=True)
    own, children = _self_cpu(), _children_cpu()
    start = time.perf_counter()
    summary = collect(CollectConfig(task="pick_place", iteration=1, dataset=root, episodes=episodes,
                                    task_options=options, cameras=(CAMERA,), camera_size=size, camera_codec=codec))
    return summary.frames, time.perf_counter() - start, _self_cpu() - own, _children_cpu() - children


TIMED = {  # part of the loop → (module or class, function)
    "env step": (episode_module.EpisodeRun, "act"),
    "render": (episode_module.EpisodeRun, "render"),
    "frames stacked at an episode's end": (episode_module.EpisodeRun, "episode"),
    "starting the encoding process": (CameraStreams, "__init__"),
    "frames to the encoding process": (CameraStreams, "add"),
    "waiting for the encoder at a commit": (CameraStreams, "encoded"),
    "commit (parquet, metadata, video files)": (DipaDataset, "append_episodes"),
    "creating the dataset": (collect_module, "open_for_collection"),
    "compacting the dataset": (DipaDataset, "compact"),
    "ending the encoding process": (CameraStreams, "close"),
}
IN_EPISODE = ("env step", "render", "frames stacked at an episode's end")
"""The parts of ``TIMED`` inside an episode (``run_operator_episode``)."""
REST = "the rest (env made, operator, folders...)"
"""Outside the episodes and ``TIMED``: the env and its renderer made and closed, the operator
attached, the scratch folder, the frames ``breakdown`` keeps."""
CAPTURED_EPISODES = 4
"""Episodes whose frames ``breakdown(keep_frames=True)`` keeps for ``encoder_split``."""


def breakdown(run, keep_frames: bool = False) -> dict:
    """Wall seconds per frame of each part of ``TIMED`` (and the operator and the rest of the
    loop: an episode's time less its env steps, renders and stacking) while ``run()`` collects,
    and the CPU seconds per frame of this process and of its children."""
    spent = dict.fromkeys([*TIMED, "episode"], 0.0)
    frames: list[np.ndarray] = []

    def timed(name, function):
        def wrapper(*args, **kwargs):
            if name == "frames to the encoding process" and keep_frames and len(frames) < CAPTURED_EPISODES:
                frames.append(next(iter(args[1].images.values())).copy())
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - start
        return wrapper

    with contextlib.ExitStack() as patches:
        for name, (owner, attr) in TIMED.items():
            original = getattr(owner, attr)
            patches.callback(setattr, owner, attr, original)
            setattr(owner, attr, timed(name, original))
        episode = timed("episode", episode_module.run_operator_episode)
        for module in (collect_module, bench_collect):  # where it is called, imported by name
            patches.callback(setattr, module, "run_operator_episode", module.run_operator_episode)
            module.run_operator_episode = episode
        cpu, children = _self_cpu(), _children_cpu()
        start = time.perf_counter()
        n = run()
        total = time.perf_counter() - start
        cpu, children = _self_cpu() - cpu, _children_cpu() - children
    in_episode = sum(spent[k] for k in IN_EPISODE)
    out = {name: spent[name] / n for name in TIMED}
    out["operator and the rest of the loop"] = (spent["episode"] - in_episode) / n
    out[REST] = (total - spent["episode"] - sum(spent[k] for k in TIMED if k not in IN_EPISODE)) / n
    out["total"], out["cpu"], out["children cpu"] = total / n, cpu / n, children / n
    if keep_frames:
        out["frames"] = frames
    return out


def encoder_split(blocks: list[np.ndarray], codec: str) -> tuple[float, float]:
    """CPU seconds per frame of the encoding process's work on ``blocks`` (episodes), done here:
    the frames encoded, and their statistics."""
    import av.logging

    os.environ["SVT_LOG"] = "1"  # as the encoding process has it: SVT-AV1's configuration not printed
    av.logging.set_libav_level(av.logging.ERROR)  # nor x264's statistics
    encode = statistics_cpu = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        video_file = VideoFile(str(Path(tmp) / "x.mp4"), 10, encoder_settings(codec))
        for block in blocks:
            sampling = stats.image_sampling(*block.shape[:3])
            start = _self_cpu()
            stats.sampled_image_stats(block, *sampling)
            middle = _self_cpu()
            video_file.write(block, sampling)  # encodes, then the same statistics
            end = _self_cpu()
            statistics_cpu += middle - start
            encode += end - middle - (middle - start)
        start = _self_cpu()
        video_file.close()
        encode += _self_cpu() - start
    n = sum(len(b) for b in blocks)
    return encode / n, statistics_cpu / n


def print_breakdown(parts: dict, codecs: list[str]) -> None:
    columns = ["env + render", *codecs]
    print("\nwhere the time goes, ms per frame (one more run of each, timed part by part):")
    print(f"  {'':42s}" + "".join(f"{c:>14s}" for c in columns))
    rows = [*TIMED, "operator and the rest of the loop", REST, "total"]
    for row in rows:
        label = "total (wall)" if row == "total" else row
        print(f"  {label:42s}" + "".join(f"{1000 * parts[c][row]:14.3f}" for c in columns))
    print(f"  {'CPU, collecting process':42s}" + "".join(f"{1000 * parts[c]['cpu']:14.3f}" for c in columns))
    print(f"  {'CPU, encoding process':42s}" + "".join(f"{1000 * parts[c]['children cpu']:14.3f}" for c in columns))
    floor = parts["env + render"]
    for codec in codecs:
        encode, stats_cpu = parts[codec]["encoder split"]
        both = parts[codec]["cpu"] + parts[codec]["children cpu"]
        print(f"  {codec}: the encoding process's work, done here: encoding {1000 * encode:.3f} ms/frame, statistics "
              f"{1000 * stats_cpu:.3f}; the rest of its CPU is its start and moving the frames")
        print(f"  {codec}: CPU time of the floor over collect's: {floor['cpu'] / both:.2f} counting both processes "
              f"(the ratio with no core to spare), {floor['cpu'] / parts[codec]['cpu']:.2f} counting the collecting "
              f"process only (the ratio with a core free for the encoder)")


def _self_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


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
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        with_dataset(Path(tmp) / "warm", options, 1, size, codecs[0])
        floor_rates, collect_rates = [], {codec: [] for codec in codecs}
        floor_cpu, collect_cpu = [], {codec: [] for codec in codecs}
        encoder_ms = {codec: [] for codec in codecs}
        for _ in range(args.repeats):
            own = _self_cpu()
            steps, seconds = env_only(task, args.episodes, (CAMERA,), size)
            floor_rates.append(steps / seconds)
            floor_cpu.append((_self_cpu() - own) / steps)
            for codec in codecs:
                frames, seconds, own, encoder_cpu = with_dataset(Path(tmp) / "ds", options, args.episodes, size, codec)
                collect_rates[codec].append(frames / seconds)
                collect_cpu[codec].append((own + encoder_cpu) / frames)
                encoder_ms[codec].append(1000 * encoder_cpu / frames)
        parts = {"env + render": breakdown(lambda: env_only(task, args.episodes, (CAMERA,), size)[0])}
        for codec in codecs:
            parts[codec] = breakdown(lambda: with_dataset(Path(tmp) / "ds", options, args.episodes, size, codec)[0],
                                     keep_frames=True)
            parts[codec]["encoder split"] = encoder_split(parts[codec].pop("frames"), codec)
    load_after = os.getloadavg()
    floor = statistics.median(floor_rates)
    print(f"pick_place N={args.objects}, camera {CAMERA} at {size[0]}x{size[1]}, {args.episodes} episodes, "
          f"median of {args.repeats} interleaved repeats; {os.cpu_count()} cores, load average (1, 5, 15 min) "
          f"{' '.join(f'{v:.1f}' for v in load_before)} before, {' '.join(f'{v:.1f}' for v in load_after)} after")
    print(f"env + operator + render only:  {floor:8.0f} steps/s   (each repeat: {[round(r) for r in floor_rates]})")
    for codec in codecs:
        rate = statistics.median(collect_rates[codec])
        print(f"dipa collect --camera-codec {codec:9s} {rate:6.0f} steps/s   (each repeat: "
              f"{[round(r) for r in collect_rates[codec]]}); "
              f"encoder CPU {statistics.median(encoder_ms[codec]):.2f} ms/frame")
        cpu_ratio = statistics.median(floor_cpu) / statistics.median(collect_cpu[codec])
        print(f"  ratio collect / env + render:  {rate / floor:6.2f}  (target >= 0.8); CPU time per frame, "
              f"env + render over collect (both processes): {cpu_ratio:.2f}")
    print_breakdown(parts, codecs)


if __name__ == "__main__":
    main()
