"""Frames/s appending episodes: dipa's writer vs LeRobot's add_frame + save_episode.

Both write the same episodes (pick-and-place-sized: 11-D state, 4-D action, mode,
iteration, disturbance) into fresh folders, side by side in one run; medians of repeats.
Beside them, the floor of dipa's commit per episode: its file operations alone — pyarrow
writing the same data and ``meta/episodes`` tables, the same JSON files and the commit
journal written, the renames — with none of the work that makes them.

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
import pyarrow as pa
import pyarrow.parquet as pq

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


def commit_files(root: Path, episodes: list[Episode]) -> list[tuple[pa.Table, pa.Table, dict[str, bytes]]]:
    """What each of dipa's commits of one episode writes: its data and ``meta/episodes``
    tables and the dataset's JSON files (as they are after the last commit)."""
    spec = DatasetSpec("bench", {}, MODES, [0, 1, 2, 3], STATE, ACTION, fps=10, method="dipa")
    with DipaDataset.create(root, spec) as ds:
        for ep in episodes:
            ds.append_episodes([ep])
    data = [pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))]
    meta = [pq.read_table(p) for p in sorted((root / "meta" / "episodes").rglob("*.parquet"))]
    texts = {name: (root / "meta" / name).read_bytes() for name in ("info.json", "stats.json", "dipa.json",
                                                                     "manifest.json")}
    return [(d, m, texts) for d, m in zip(data, meta)]


def file_operations_floor(files):
    def write(root: Path, _episodes) -> None:
        root.mkdir(parents=True)
        for data, episodes, texts in files:
            pq.write_table(data, root / "data.tmp", write_statistics=["episode_index", "index"], use_dictionary=False)
            pq.write_table(episodes, root / "episodes.tmp", write_statistics=False, use_dictionary=False)
            for name, text in texts.items():
                (root / f"{name}.tmp").write_bytes(text)
            (root / "journal.tmp").write_bytes(b'{"renames": [], "deletes": []}')
            os.replace(root / "journal.tmp", root / "journal")
            for name in ("data", "episodes", *texts):
                os.replace(root / f"{name}.tmp", root / name)
            os.unlink(root / "journal")
    return write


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
                   f"dipa, one atomic commit per {args.batch} episodes + compact": dipa_writer(args.batch),
                   "floor: the file operations of a commit per episode": file_operations_floor(
                       commit_files(scratch / "files", episodes))}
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
    print("target: >= 20x lerobot (one commit per episode)")


if __name__ == "__main__":
    main()
