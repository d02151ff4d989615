"""``train_system`` against a bare autograd loop training the same networks.

    python benchmarks/bench_train.py                      # 25k frames, 30 epochs, 3 repeats
    python benchmarks/bench_train.py --epochs 10 --repeats 1

Both sides train the action policy (manual steps) and the mode policy (every step) of a
synthetic 4-mode task (state 11-D, action 4-D) on the same training episodes, with the same
MLP, Adam, batch size and epoch count, early stopping off. The bare loop is the textbook one
(``loss.backward()``, ``torch.optim.Adam``); ``train_system`` steps with the hand-written
backward pass of ``learning/fit.py`` and also does its validation pass every epoch, keeps the
best weights, and writes the checkpoint. Runs alternate and the medians are compared; the
target is a ratio ≤ 1.2, i.e. at most 20 % over the bare loop.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dipa_cli.dataset.episode import Episode
from dipa_cli.learning.networks import MLP
from dipa_cli.learning.normalize import Normalizer
from dipa_cli.learning.train import TrainConfig, split_episodes, train_system
from dipa_cli.methods import get_method
from dipa_cli.tasks.base import Mode, Task

STATE = tuple(f"s{i}" for i in range(11))
ACTION = ("dx", "dy", "dz", "dtheta")


class SyntheticTask(Task):
    name = "bench-synthetic"
    config = {}
    modes = (Mode(0, "auto-left", False), Mode(1, "reach", True), Mode(2, "auto-up", False),
             Mode(3, "place", True))
    cycle = (0, 1, 2, 3)
    state_names = STATE
    action_names = ACTION
    action_policy_inputs = STATE[:3] + STATE[4:]
    fps = 10
    max_steps = 500

    def auto_action(self, mode, state):
        return np.full(4, 1.0 if mode == 0 else -1.0, np.float32)

    def make_env(self, render_mode=None):
        raise NotImplementedError


def make_episodes(frames: int, length: int = 500, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(11, 4)).astype(np.float32)
    episodes = []
    for i in range(frames // length):
        state = rng.normal(size=(length, 11)).astype(np.float32)
        mode = (np.arange(length) * 4 // length).astype(np.int64)
        state[:, 0] += mode
        action = np.tanh(state @ mixing)
        episodes.append(Episode(state=state, action=action, disturbance=np.zeros_like(action),
                                mode=mode, iteration=1, index=i))
    return episodes


def bare_loop(episodes, train_pos, task, epochs, batch, lr, seed):
    """The same two networks trained with nothing but the torch essentials."""
    train = [episodes[i] for i in train_pos]
    states = np.concatenate([ep.state for ep in train])
    actions = np.concatenate([ep.action for ep in train])
    modes = np.concatenate([ep.mode for ep in train])
    manual = np.isin(modes, task.manual_modes)
    columns = [task.state_names.index(n) for n in task.action_policy_inputs]
    xa = states[manual][:, columns]
    jobs = [(Normalizer.fit(xa).normalize(xa), Normalizer.fit(actions[manual]).normalize(
        actions[manual]), 4, F.mse_loss),
            (Normalizer.fit(states).normalize(states), modes, 4, F.cross_entropy)]
    torch.manual_seed(seed)
    for x, y, out_dim, loss_fn in jobs:
        x, y = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(y)
        net = MLP(x.shape[1], out_dim, (64, 64))
        optimizer = torch.optim.Adam(net.parameters(), lr=lr, fused=True)  # its fastest CPU variant
        for _ in range(epochs):
            order = torch.randperm(len(x))
            xs, ys = x[order], y[order]
            for start in range(0, len(x), batch):
                loss = loss_fn(net(xs[start:start + batch]), ys[start:start + batch])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=25_000)
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads for both")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    task, method = SyntheticTask(), get_method("dipa")
    episodes = make_episodes(args.frames)
    config = TrainConfig(epochs=args.epochs, patience=None, device="cpu", seed=0,
                         threads=args.threads)
    train_pos, _, _ = split_episodes(len(episodes), config.val_fraction, config.seed)
    print(f"{args.frames} frames in {len(episodes)} episodes, {len(train_pos)} for training; "
          f"{args.epochs} epochs, batch {config.batch_size}, {args.threads} thread(s)")

    ours, bare = [], []
    with tempfile.TemporaryDirectory() as tmp:
        train_system(episodes[:2], task, method, TrainConfig(epochs=1), Path(tmp) / "warm-up")
        for r in range(args.repeats):
            started = time.perf_counter()
            train_system(episodes, task, method, config, Path(tmp) / f"run{r}")
            ours.append(time.perf_counter() - started)
            started = time.perf_counter()
            bare_loop(episodes, train_pos, task, args.epochs, config.batch_size, config.lr, r)
            bare.append(time.perf_counter() - started)
            print(f"  repeat {r + 1}: train_system {ours[-1]:.2f} s, bare loop {bare[-1]:.2f} s")
    ratio = statistics.median(ours) / statistics.median(bare)
    print(f"median train_system {statistics.median(ours):.2f} s, bare loop "
          f"{statistics.median(bare):.2f} s, ratio {ratio:.2f} (target ≤ 1.2)")


if __name__ == "__main__":
    main()
