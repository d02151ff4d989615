"""Ten seeds trained as one stack (``train_systems``) against the same ten trained one by one
(``train_system``), and against the matrix-product floors of both.

    python benchmarks/bench_stacked.py --work /tmp/floors-work            # 10 seeds, 3 repeats
    python benchmarks/bench_stacked.py --work /tmp/floors-work --seeds 5 --repeats 5

The data is a study-sized training set: DIPA at N = 3, iterations 1..5 of one run of the study's
loop (made once in ``--work`` by ``bench_floors.py``'s set-up), trained as the study trains
(300 epochs at most, patience 20); the seeds differ in their validation split, initialisation
and minibatch order, so they stop at different epochs. The two sides alternate; medians of the
repeats, in this process's CPU time (wall time on a shared machine also counts other work's
turns). Both sides must write the same checkpoints, byte for byte (checked here).

The floors are the products alone, with the shapes and layouts of the training steps, for as
many epochs as each network ran: one by one, ``bench_floors.py``'s ``mm`` calls per network;
stacked, the stack's own schedule — for every epoch the networks still training, their full
minibatches as one ``bmm``/``baddbmm`` per product, each short last minibatch and each
validation pass as ``mm`` calls of its own.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_floors import TRAIN, cpu_time, epoch_products, prepare  # noqa: E402


def stacked_products(dims: list[int], rows: list[int], val_rows: list[int], epochs: list[int], batch: int):
    """A callable doing every matrix product of one network spec's stacked training."""
    import torch

    g = torch.Generator().manual_seed(0)
    m = len(rows)
    weights = [torch.randn(m, b, a, generator=g) for a, b in zip(dims[:-1], dims[1:])]
    biases = [torch.randn(m, 1, b, generator=g) for b in dims[1:]]
    grads = [torch.empty_like(w) for w in weights]
    x = torch.randn(m, batch, dims[0], generator=g)
    acts = [torch.randn(m, batch, d, generator=g) for d in dims[1:]]
    deltas = [torch.randn(m, batch, d, generator=g) for d in dims[1:]]
    x_val = [torch.randn(max(v, 1), dims[0], generator=g) for v in val_rows]
    val_acts = [[torch.empty(len(xv), d) for d in dims[1:]] for xv in x_val]

    def products(full: int, short: list[tuple[int, int]]) -> None:
        if full:
            h = x[:full]
            for w, b, z in zip(weights, biases, acts):
                torch.baddbmm(b[:full], h, w[:full].transpose(1, 2), out=z[:full])
                h = z[:full]
            for i in range(len(weights) - 1, -1, -1):
                below = acts[i - 1][:full] if i else x[:full]
                torch.bmm(deltas[i][:full].transpose(1, 2), below, out=grads[i][:full])
                if i:
                    torch.bmm(deltas[i][:full], weights[i][:full], out=deltas[i - 1][:full])
        for q, r in short:
            h = x[q, :r]
            for w, b, z in zip(weights, biases, acts):
                torch.addmm(b[q, 0], h, w[q].t(), out=z[q, :r])
                h = z[q, :r]
            for i in range(len(weights) - 1, -1, -1):
                below = acts[i - 1][q, :r] if i else x[q, :r]
                torch.mm(deltas[i][q, :r].t(), below, out=grads[i][q])
                if i:
                    torch.mm(deltas[i][q, :r], weights[i][q], out=deltas[i - 1][q, :r])

    order = sorted(range(m), key=lambda p: -rows[p])  # as the stack orders its networks

    def run() -> None:
        for epoch in range(1, max(epochs) + 1):
            active = [p for p in order if epochs[p] >= epoch]
            for j in range(0, max(rows[p] for p in active), batch):
                taking = [(q, min(rows[p] - j, batch)) for q, p in enumerate(active) if rows[p] > j]
                full = sum(1 for _, r in taking if r == batch)
                products(full, [(q, r) for q, r in taking[full:]])
            for p in active:
                if val_rows[p]:
                    h = x_val[p]
                    for w, z in zip(weights, val_acts[p]):
                        torch.mm(h, w[p].t(), out=z)
                        h = z

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dipa-floors")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    import torch

    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.train import TrainConfig, TrainJob, train_system, train_systems
    from dipa_cli.loop.steps import dataset_task_and_method

    run = prepare(args.work, n_objects=3, iterations=5)
    ds = DipaDataset.open(run)
    task, method = dataset_task_and_method(ds, None)
    episodes = ds.episodes(range(1, 6))
    configs = [TrainConfig(seed=s, **TRAIN) for s in range(args.seeds)]
    torch.set_num_threads(configs[0].threads)
    scratch = Path(tempfile.mkdtemp(prefix="stacked-"))
    try:
        jobs = [TrainJob(episodes, c, scratch / "stacked" / str(c.seed)) for c in configs]
        alone_dirs = [scratch / "alone" / str(c.seed) for c in configs]
        times = {key: [] for key in ("stacked", "alone", "stacked_floor", "alone_floor")}
        results = train_systems(jobs, task, method)
        entries = json.loads((results[0].out_dir / "system.json").read_text())["networks"]
        floors_stacked, floors_alone, epochs = [], [], []
        for name in results[0].networks:
            fits = [r.networks[name] for r in results]
            dims = [len(entries[name]["inputs"]), *configs[0].hidden, len(entries[name]["outputs"])]
            floors_stacked.append(stacked_products(dims, [f.train_steps for f in fits], [f.val_steps for f in fits],
                                                   [f.epochs_run for f in fits], configs[0].batch_size))
            floors_alone += [(epoch_products(dims, f.train_steps, f.val_steps, configs[0].batch_size)[0], f.epochs_run)
                             for f in fits]
            epochs += [f.epochs_run for f in fits]
        for _ in range(args.repeats):
            times["stacked"].append(cpu_time(lambda: train_systems(jobs, task, method)))
            times["alone"].append(cpu_time(lambda: [train_system(episodes, task, method, c, d)
                                                    for c, d in zip(configs, alone_dirs)]))
            times["stacked_floor"].append(sum(cpu_time(f) for f in floors_stacked))
            times["alone_floor"].append(sum(n * cpu_time(f, 3) for f, n in floors_alone))
        for job, theirs in zip(jobs, alone_dirs):
            for f in sorted(theirs.iterdir()):
                if (job.out_dir / f.name).read_bytes() != f.read_bytes():
                    raise RuntimeError(f"stacked and one by one differ: {job.out_dir / f.name}")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    med = {key: statistics.median(v) for key, v in times.items()}
    print(f"{args.seeds} seeds of DIPA N=3 iteration 5 ({len(episodes)} episodes), epochs run per network "
          f"{min(epochs)}–{max(epochs)}; CPU seconds, median of {args.repeats} alternating repeats, "
          f"{configs[0].threads} torch thread(s); checkpoints identical byte for byte")
    print(f"  one by one {med['alone']:7.1f} s   its products alone {med['alone_floor']:6.1f} s   "
          f"real ÷ floor {med['alone'] / med['alone_floor']:.2f}")
    print(f"  stacked    {med['stacked']:7.1f} s   its products alone {med['stacked_floor']:6.1f} s   "
          f"real ÷ floor {med['stacked'] / med['stacked_floor']:.2f} (target ≤ 1.5)")
    print(f"  one by one ÷ stacked {med['alone'] / med['stacked']:.2f} (target ≥ 1.5)")


if __name__ == "__main__":
    main()
