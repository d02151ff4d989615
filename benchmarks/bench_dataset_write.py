"""Frames/s appending episodes: dipa's writer vs LeRobot's add_frame + save_episode.

Both write the same episodes (pick-and-place-sized: 11-D state, 4-D action, mode,
iteration, disturbance) into fresh folders, side by side in one run; medians of repeats.

    python benchmarks/bench_dataset_write.py [--episodes 20] [--length 250] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

from dipa_cli.dataset import DatasetSpec, DipaDataset, Episode

MODES = [{"id": i, "name": f"m{i}", "manual": bool(i % 2)} for i in range(4)]
STATE = [f"s{i}" for i in range(11)]
ACTION = ["dx", "dy", "dz", "dtheta"]


def make_episodes(n: int, length: int) -> list[Episode]:
    rng = np.random.default_rng(0)
    eps = []
    for i in range(n):
        mode = (np.arange(length) * 4 // length).astype(np.int64)
        eps.append(Episode(state=rng.normal(size=(length, 11)), action=rng.normal(size=(length, 4)),
                           disturbance=rng.normal(size=(length, 4)) * (mode % 2 == 1)[:, None],
                           mode=mode, iteration=1, seed=i, success=True))
    return eps


def dipa_writer(per_commit: int):
    def write(root: Path, episodes: list[Episode]) -> None:
        spec = DatasetSpec("bench", {}, MODES, [0, 1, 2, 3], STATE, ACTION, fps=10, method="dipa")
        with DipaDataset.create(root, spec) as ds:
            for i in range(0, len(episodes), per_commit):
                ds.append_episodes(episodes[i:i + per_commit])
            ds.compact()
    return write


def write_lerobot(root: Path, episodes: list[Episode]) -> None:
    from lerobot.datasets import LeRobotDataset

    vec = lambda names: {"dtype": "float32", "shape": (len(names),), "names": names}  # noqa: E731
    one = {"dtype": "int64", "shape": (1,), "names": None}
    ds = LeRobotDataset.create("bench/lerobot", fps=10, root=root, use_videos=False, features={
        "observation.state": vec(STATE), "action": vec(ACTION), "disturbance": vec(ACTION),
        "mode": one, "iteration": one})
    for ep in episodes:
        for t in range(len(ep)):
            ds.add_frame({"observation.state": ep.state[t], "action": ep.action[t],
                          "disturbance": ep.disturbance[t], "mode": np.array([ep.mode[t]], np.int64),
                          "iteration": np.array([ep.iteration], np.int64), "task": "bench"})
        ds.save_episode()
    ds.finalize()


def timed(writer, episodes, scratch: Path, name: str) -> float:
    root = scratch / name
    shutil.rmtree(root, ignore_errors=True)
    start = time.perf_counter()
    writer(root, episodes)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--length", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=10, help="episodes per commit in the batched run")
    args = parser.parse_args()
    episodes = make_episodes(args.episodes, args.length)
    frames = args.episodes * args.length
    import lerobot.datasets  # noqa: F401  (import time is not write time)

    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        writers = {"lerobot add_frame + save_episode + finalize": write_lerobot,
                   "dipa, one atomic commit per episode + compact": dipa_writer(1),
                   f"dipa, one atomic commit per {args.batch} episodes + compact": dipa_writer(args.batch)}
        for writer in writers.values():
            timed(writer, episodes[:2], scratch, "warm")
        times = {name: [] for name in writers}
        for _ in range(args.repeats):  # interleaved, so machine load hits every writer alike
            for name, writer in writers.items():
                times[name].append(timed(writer, episodes, scratch, "run"))
    rates = {name: frames / statistics.median(t) for name, t in times.items()}
    baseline = rates["lerobot add_frame + save_episode + finalize"]
    print(f"{args.episodes} episodes x {args.length} frames, median of {args.repeats} interleaved repeats")
    for name, rate in rates.items():
        print(f"{name:50s} {rate:9.0f} frames/s  {rate / baseline:6.1f}x lerobot")
    print("target: >= 20x lerobot")


if __name__ == "__main__":
    main()
