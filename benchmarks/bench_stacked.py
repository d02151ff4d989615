"""Ten seeds trained as one stack (``train_systems``) against the same ten trained one by one
(``train_system``), and against the stack's matrix-product floor.

    python benchmarks/bench_stacked.py                    # 10 seeds, 3 repeats
    python benchmarks/bench_stacked.py --seeds 5 --repeats 5

The data is a study-sized training set: DIPA at N = 3, iterations 1..5 of one run of the study's
loop (made once in ``--work`` by ``bench_floors.py``'s set-up), trained as the study trains
(300 epochs at most, patience 20). The two sides alternate; medians of the repeats, in wall
time and in this process's CPU time (less disturbed by other work on a shared machine). The
floor is ``bench_floors.py``'s: each network's matrix products alone, for as many epochs as it
ran, in CPU time. Both sides write the same checkpoints (checked here, byte for byte).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_floors import TRAIN, cpu_time, epoch_products, prepare  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dipa-floors")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    import torch

    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.train import TrainConfig, train_system, train_systems
    from dipa_cli.loop.steps import dataset_task_and_method

    run = prepare(args.work, n_objects=3, iterations=5)
    ds = DipaDataset.open(run)
    task, method = dataset_task_and_method(ds, None)
    episodes = ds.episodes(range(1, 6))
    configs = [TrainConfig(seed=s, **TRAIN) for s in range(args.seeds)]
    torch.set_num_threads(configs[0].threads)
    scratch = Path(tempfile.mkdtemp(prefix="stacked-"))
    try:
        stacked_dirs = [scratch / "stacked" / str(c.seed) for c in configs]
        alone_dirs = [scratch / "alone" / str(c.seed) for c in configs]
        times = {key: [] for key in ("stacked", "alone", "stacked_cpu", "alone_cpu")}
        for _ in range(args.repeats):
            wall, cpu = time.perf_counter(), time.process_time()
            results = train_systems(episodes, task, method, configs, stacked_dirs)
            times["stacked"].append(time.perf_counter() - wall)
            times["stacked_cpu"].append(time.process_time() - cpu)
            wall, cpu = time.perf_counter(), time.process_time()
            for config, out in zip(configs, alone_dirs):
                train_system(episodes, task, method, config, out)
            times["alone"].append(time.perf_counter() - wall)
            times["alone_cpu"].append(time.process_time() - cpu)
        for a, b in zip(stacked_dirs, alone_dirs):
            for f in sorted(b.iterdir()):
                if (a / f.name).read_bytes() != f.read_bytes():
                    raise RuntimeError(f"stacked and one-by-one differ: {a / f.name}")

        floor, epochs = 0.0, []
        for result in results:
            entries = json.loads((result.out_dir / "system.json").read_text())["networks"]
            for name, fit in result.networks.items():
                dims = [len(entries[name]["inputs"]), *configs[0].hidden, len(entries[name]["outputs"])]
                run_epoch, _ = epoch_products(dims, fit.train_steps, fit.val_steps, configs[0].batch_size)
                floor += fit.epochs_run * statistics.median(cpu_time(run_epoch, 3) for _ in range(3))
                epochs.append(fit.epochs_run)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    med = {key: statistics.median(v) for key, v in times.items()}
    print(f"{args.seeds} seeds of DIPA N=3 iteration 5 ({len(episodes)} episodes), epochs run per network "
          f"{min(epochs)}–{max(epochs)}; median of {args.repeats} alternating repeats, "
          f"{configs[0].threads} torch thread(s); identical checkpoints")
    print(f"  one by one {med['alone']:7.1f} s wall {med['alone_cpu']:7.1f} s CPU")
    print(f"  stacked    {med['stacked']:7.1f} s wall {med['stacked_cpu']:7.1f} s CPU")
    print(f"  products alone (floor) {floor:5.1f} s")
    print(f"  one by one ÷ stacked: {med['alone'] / med['stacked']:.2f} wall, "
          f"{med['alone_cpu'] / med['stacked_cpu']:.2f} CPU (target ≥ 1.5)")
    print(f"  stacked ÷ floor: {med['stacked_cpu'] / floor:.2f} CPU (target ≤ 1.5); "
          f"one by one ÷ floor {med['alone_cpu'] / floor:.2f}")


if __name__ == "__main__":
    main()
