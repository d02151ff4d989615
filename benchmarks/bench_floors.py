"""Real times next to their floors: the matrix products of a study-sized training, the bare
physics of an evaluation batch and of a collection batch.

    python benchmarks/bench_floors.py                         # DIPA, N = 3, iteration 5
    python benchmarks/bench_floors.py --work /tmp/floors --repeats 5 --episodes 30
    python benchmarks/bench_floors.py --work /tmp/floors --repeats 15 --rollouts-only

Set-up (once per ``--work`` folder, resumable): one run of the pick-and-place study's loop,
``dipa run`` for DIPA at N objects, 5 iterations × 10 episodes, 300 epochs with patience 20.
Then, each measured ``--repeats`` times, interleaved, medians of this process's CPU time (on a
shared machine wall time also counts the time other work holds the core):

- training: ``train_system`` on the episodes of iterations 1..k, as the study trains it, against
  the same networks' matrix products alone (``torch.mm`` of each layer's shapes, the forward
  pass, the weight gradients and the back-propagated deltas of every minibatch, and the
  validation forward pass; as many epochs as the training ran). The FLOPs are counted and the
  products' GFLOP/s on this machine printed;
- evaluation: ``evaluate`` (one worker, as the study runs it; and, alternating with it, with its
  test episodes run one at a time instead of stepped together) of the iteration-k system against
  bare ``mj_step`` calls making the same physics steps: every call the env made, recorded with
  its actuator targets, replayed from the same reset states (checked to end in the same state);
- collection: ``collect`` of fresh episodes with the scripted operator (iteration 1, into an
  empty dataset made beforehand) against its bare physics, recorded and replayed the same way.

Each ratio is also given repeat by repeat (a real run and its floor measured seconds apart): on a
shared machine their spread is the noise a single run carries.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_env import StepRecorder, bare_replay_seconds  # noqa: E402

TRAIN = {"epochs": 300, "patience": 20}


def prepare(work: Path, n_objects: int, iterations: int) -> Path:
    """The study's loop for one DIPA run; returns the run's dataset folder."""
    from dipa_cli.loop.run import RunConfig, run_experiment

    config = RunConfig(task="pick_place", methods=["dipa"], out=work, iterations=iterations, episodes=10,
                       seeds=1, task_grid={"n_objects": [n_objects]}, test_episodes=10, train=dict(TRAIN),
                       workers=1)
    run_experiment(config)
    return work / config.runs()[0].name


# Training -------------------------------------------------------------------------------

def layer_dims(fit) -> list[int]:
    from dipa_cli.learning.train import TrainConfig

    return [fit["inputs"], *TrainConfig().hidden, fit["outputs"]]


def product_flops(dims: list[int], rows: int, backward: bool = True) -> int:
    """Multiply-adds × 2 of one forward (and backward) pass of an MLP on ``rows`` rows."""
    flops = 0
    for layer, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        flops += 2 * rows * a * b  # forward
        if backward:
            flops += 2 * rows * a * b  # weight gradient
            if layer:
                flops += 2 * rows * a * b  # delta to the layer below
    return flops


def epoch_products(dims: list[int], train_rows: int, val_rows: int, batch: int):
    """A callable doing one epoch's matrix products alone, with the training step's shapes and
    layouts (``learning/fit.py``), and that epoch's FLOPs."""
    import torch

    g = torch.Generator().manual_seed(0)
    weights = [torch.randn(b, a, generator=g) for a, b in zip(dims[:-1], dims[1:])]
    grads = [torch.empty_like(w) for w in weights]
    batch = min(batch, train_rows)
    sizes = [min(batch, train_rows - s) for s in range(0, train_rows, batch)]
    x = torch.randn(batch, dims[0], generator=g)
    acts = [torch.randn(batch, d, generator=g) for d in dims[1:]]
    deltas = [torch.randn(batch, d, generator=g) for d in dims[1:]]
    x_val = torch.randn(max(val_rows, 1), dims[0], generator=g)
    val_acts = [torch.empty(len(x_val), d) for d in dims[1:]]

    def run() -> None:
        for rows in sizes:
            h = x[:rows]
            for w, z in zip(weights, acts):
                torch.mm(h, w.t(), out=z[:rows])
                h = z[:rows]
            for i in range(len(weights) - 1, -1, -1):
                below = acts[i - 1][:rows] if i else x[:rows]
                torch.mm(deltas[i][:rows].t(), below, out=grads[i])
                if i:
                    torch.mm(deltas[i][:rows], weights[i], out=deltas[i - 1][:rows])
        if val_rows:
            h = x_val
            for w, z in zip(weights, val_acts):
                torch.mm(h, w.t(), out=z)
                h = z

    flops = sum(product_flops(dims, rows) for rows in sizes) + product_flops(dims, val_rows, backward=False)
    return run, flops


def cpu_time(fn, repeats: int = 1) -> float:
    """This process's CPU seconds per call of ``fn``: on a shared machine, unlike wall time,
    they do not count the time other work holds the core."""
    started = time.process_time()
    for _ in range(repeats):
        fn()
    return (time.process_time() - started) / repeats


# Rollouts -------------------------------------------------------------------------------

def recorded(env, run_episode, seeds) -> list[tuple[int, list, np.ndarray]]:
    """Runs ``run_episode(seed)`` for each seed with the env's mj_step calls logged."""
    mujoco, env._mujoco = env._mujoco, StepRecorder(env._mujoco)
    try:
        out = []
        for seed in seeds:
            env._mujoco.calls = []
            run_episode(seed)
            out.append((seed, env._mujoco.calls, env.data.qpos.copy()))
        return out
    finally:
        env._mujoco = mujoco


def evaluation_calls(run: Path, iteration: int, episodes: int):
    """The env, the mj_step calls and the step count of ``evaluate``'s test episodes (test seed
    0) for the run's trained system."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.checkpoints import load_set
    from dipa_cli.operators.registry import load_operator
    from dipa_cli.rollout.evaluate import STALL_STEPS, _run_episode
    from dipa_cli.rollout.seeding import episode_seed
    from dipa_cli.tasks.registry import load_task

    ds = DipaDataset.open(run)
    task = load_task(ds.task_name, **ds.task_config)
    system = load_set(run, iteration, task).systems[0]
    judge, env = load_operator("scripted", task), task.make_env()
    steps, seeds = [0], {}

    def episode(env_seed: int) -> None:
        result, _ = _run_episode(task, env, system, judge, env_seed=env_seed, rng=seeds[env_seed],
                                 constrained=True, stall_steps=STALL_STEPS)
        steps[0] += result["steps"]

    for e in range(episodes):
        env_seed, rng = episode_seed(0, "evaluate", e)  # evaluate's test seed 0
        seeds[env_seed] = rng
    return env.unwrapped, recorded(env.unwrapped, episode, list(seeds)), steps[0]


def collection_calls(n_objects: int, episodes: int, seed: int):
    from dipa_cli.methods import get_method
    from dipa_cli.operators.registry import load_operator
    from dipa_cli.rollout.collect import resolve_task
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.rollout.seeding import episode_seed

    task = resolve_task("pick_place", {"n_objects": n_objects}, get_method("dipa"))
    operator, env = load_operator("scripted", task), task.make_env()
    none, steps, rngs = Disturbance(None, len(task.action_names)), [0], {}

    def episode(env_seed: int) -> None:
        steps[0] += len(run_operator_episode(task, env, operator, seed=env_seed, disturbance=none,
                                             rng=rngs[env_seed], iteration=1))

    for j in range(episodes):
        env_seed, rng = episode_seed(seed, "collect", 1, j)
        rngs[env_seed] = rng
    return env.unwrapped, recorded(env.unwrapped, episode, list(rngs)), steps[0]


@contextlib.contextmanager
def one_episode_at_a_time():
    """``evaluate`` as it ran before test episodes were stepped together."""
    from dipa_cli.rollout import evaluate

    width, evaluate.LOCKSTEP_EPISODES = evaluate.LOCKSTEP_EPISODES, 1
    try:
        yield
    finally:
        evaluate.LOCKSTEP_EPISODES = width


def fresh_dataset(root: Path, n_objects: int) -> None:
    """An empty DIPA pick-and-place dataset at ``root``: ``collect`` then appends to it, as every
    collection of a run but its first does (creating the dataset costs more than appending)."""
    from dipa_cli.methods import get_method
    from dipa_cli.rollout.collect import open_for_collection, resolve_task

    shutil.rmtree(root, ignore_errors=True)
    method = get_method("dipa")
    open_for_collection(root, resolve_task("pick_place", {"n_objects": n_objects}, method), method).close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dipa-floors")
    parser.add_argument("--objects", type=int, default=3)
    parser.add_argument("--iters", type=int, default=5, help="the study's iterations; the last is measured")
    parser.add_argument("--episodes", type=int, default=10, help="test and collected episodes measured")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rollouts-only", action="store_true",
                        help="only evaluation and collection (more repeats in the same time)")
    args = parser.parse_args()

    import torch

    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.train import TrainConfig, train_system
    from dipa_cli.loop.steps import dataset_task_and_method
    from dipa_cli.rollout.collect import CollectConfig, collect
    from dipa_cli.rollout.evaluate import EvaluateConfig, evaluate

    run = prepare(args.work, args.objects, args.iters)
    k = args.iters
    ds = DipaDataset.open(run)
    task, method = dataset_task_and_method(ds, None)
    episodes = ds.episodes(range(1, k + 1))
    config = TrainConfig(seed=0, **TRAIN)
    torch.set_num_threads(config.threads)
    scratch = Path(tempfile.mkdtemp(prefix="floors-"))
    try:
        products, flops, result = [], 0, None
        if not args.rollouts_only:
            result = train_system(episodes, task, method, config, scratch / "system")
            entries = json.loads((scratch / "system" / "system.json").read_text())["networks"]
            for name, fit in result.networks.items():
                dims = [len(entries[name]["inputs"]), *config.hidden, len(entries[name]["outputs"])]
                run_epoch, epoch_flops = epoch_products(dims, fit.train_steps, fit.val_steps, config.batch_size)
                products.append((run_epoch, fit.epochs_run))
                flops += epoch_flops * fit.epochs_run
        eval_env, eval_calls, eval_steps = evaluation_calls(run, k, args.episodes)
        coll_env, coll_calls, coll_steps = collection_calls(args.objects, args.episodes, seed=1)

        times = {key: [] for key in ("train", "products", "evaluate", "evaluate_alone", "eval_bare", "collect",
                                     "collect_bare")}
        for repeat in range(args.repeats):
            if not args.rollouts_only:
                times["train"].append(cpu_time(lambda: train_system(episodes, task, method, config,
                                                                    scratch / "system")))
                times["products"].append(sum(epochs * cpu_time(run_epoch, 3) for run_epoch, epochs in products))
            for key in ("evaluate", "evaluate_alone")[::1 if repeat % 2 == 0 else -1]:
                with one_episode_at_a_time() if key == "evaluate_alone" else contextlib.nullcontext():
                    times[key].append(cpu_time(lambda: evaluate(EvaluateConfig(
                        dataset=run, iteration=k, episodes=args.episodes, seed=0, workers=1, name=key))))
            times["eval_bare"].append(bare_replay_seconds(eval_env, eval_calls))
            fresh_dataset(scratch / "collect", args.objects)
            times["collect"].append(cpu_time(lambda: collect(CollectConfig(
                task="pick_place", iteration=1, dataset=scratch / "collect", episodes=args.episodes,
                task_options={"n_objects": args.objects}, seed=1))))
            times["collect_bare"].append(bare_replay_seconds(coll_env, coll_calls))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    med = {key: statistics.median(v) for key, v in times.items() if v}

    def paired(floor: str, real: str) -> str:
        """Each repeat's own ratio, measured seconds apart: the spread shows the machine's noise."""
        ratios = sorted(f / r for f, r in zip(times[floor], times[real]))
        return f"per repeat {ratios[0]:.2f}–{ratios[-1]:.2f}, median {statistics.median(ratios):.2f}"

    print(f"pick_place N={args.objects}, DIPA iteration {k} ({len(episodes)} episodes); CPU seconds, "
          f"median of {args.repeats} interleaved repeats, {config.threads} torch thread(s)")
    if result is not None:
        fits = ", ".join(f"{n}: {f.train_steps} rows, {f.epochs_run} epochs" for n, f in result.networks.items())
        print(f"training ({fits}):")
        print(f"  train_system {med['train']:7.2f} s   products alone {med['products']:6.2f} s "
              f"({flops / 1e9:.1f} GFLOP, {flops / med['products'] / 1e9:.0f} GFLOP/s)   "
              f"real ÷ floor {med['train'] / med['products']:.2f}")
        print(f"  floor ÷ real {paired('products', 'train')}")
    print(f"evaluation ({args.episodes} test episodes, {eval_steps} steps):")
    print(f"  evaluate {med['evaluate']:7.2f} s   bare physics {med['eval_bare']:6.2f} s   "
          f"bare ÷ real {med['eval_bare'] / med['evaluate']:.2f} ({paired('eval_bare', 'evaluate')})")
    print(f"  one episode at a time {med['evaluate_alone']:.2f} s "
          f"(bare ÷ real {med['eval_bare'] / med['evaluate_alone']:.2f}): "
          f"lock-stepped {med['evaluate_alone'] / med['evaluate']:.2f}× faster")
    print(f"collection ({args.episodes} episodes, {coll_steps} steps):")
    print(f"  collect {med['collect']:8.2f} s   bare physics {med['collect_bare']:6.2f} s   "
          f"bare ÷ real {med['collect_bare'] / med['collect']:.2f} ({paired('collect_bare', 'collect')})")


if __name__ == "__main__":
    main()
