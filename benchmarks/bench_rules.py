"""The dataset rules' share of `dipa collect` and `dipa train` time.

A collection appending to a dataset checks the files already there before it appends
(``check_files``: every data and episodes file's footer; ``DatasetReader.check_frames``: the
frames, read in full only from the files that the record of checked files, ``dataset/checked.py``,
does not show unchanged since they were checked here), checks each new episode (``_check_episode``)
and records the file it commits as checked (``_record_checked``, and ``checked.save`` when it
closes); training checks each data file it reads (``rules.column_problems``,
``frame_problems``, ``episode_problems``). Each repeat runs one command in-process with the rule
calls inside it timed, so the checks' time and the command's total come from the same run; the
share printed is the median of the repeats' shares (with their range, the data files
``check_frames`` read in full, and the median time of each check). Shares are of CPU time (the
process's, the checks' in it), which a busy machine does not inflate, and of wall-clock time. Rows:

- ``collect +NEW to E``: a dataset of E episodes collected here, NEW more appended;
- ``... (a copy)``: the same append to a copy of that dataset, whose files the record cannot vouch
  for (new inodes and change times), so every one is read in full, as before the record existed;
- ``train``: one seed on the dataset of the largest E.

    PYTHONPATH=$PWD python benchmarks/bench_rules.py [--existing 50,200] [--new 10] [--epochs 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import checked, reader, rules, writer


class Clock:
    """Wraps functions so that the time spent in them (outermost calls only) adds up: wall-clock
    seconds, and CPU seconds of this process (on a busy machine a process waits for a core for
    milliseconds at a time, and whichever function it was in when it waited pays for it)."""

    def __init__(self):
        self.seconds = 0.0
        self.cpu_seconds = 0.0
        self.by_name: dict[str, float] = {}
        self._depth = 0
        self._restore = []

    def wrap(self, owner, name: str) -> None:
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            self._depth += 1
            started, cpu_started = time.perf_counter(), time.process_time()
            try:
                return original(*args, **kwargs)
            finally:
                self._depth -= 1
                if self._depth == 0:
                    spent = time.process_time() - cpu_started
                    self.seconds += time.perf_counter() - started
                    self.cpu_seconds += spent
                    self.by_name[name] = self.by_name.get(name, 0.0) + spent

        setattr(owner, name, timed)
        self._restore.append((owner, name, original))

    def unwrap(self) -> None:
        for owner, name, original in reversed(self._restore):
            setattr(owner, name, original)
        self._restore.clear()


COLLECT_CHECKS = [(writer, "check_files"), (reader.DatasetReader, "check_frames"),
                  (writer.DatasetWriter, "_check_episode"), (writer.DatasetWriter, "_record_checked"),
                  (checked, "save")]
TRAIN_CHECKS = [(rules, "column_problems"), (rules, "frame_problems"), (rules, "episode_problems")]


def dipa(*args) -> tuple[float, float]:
    """Wall-clock and CPU seconds of one in-process run of ``dipa args``."""
    started, cpu_started = time.perf_counter(), time.process_time()
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return time.perf_counter() - started, time.process_time() - cpu_started


@dataclass
class Run:
    wall: float
    cpu: float
    checks_wall: float
    checks_cpu: float
    by_check: dict[str, float]
    """CPU seconds of each check."""
    read: int
    """Data files ``check_frames`` read in full."""


def timed(args, checks) -> Run:
    """One in-process run of ``dipa args`` with the functions ``checks`` timed."""
    clock, read = Clock(), []
    for owner, name in checks:
        clock.wrap(owner, name)
    original = reader.DatasetReader._checked_columns
    reader.DatasetReader._checked_columns = lambda *a: read.append(1) or original(*a)
    try:
        wall, cpu = dipa(*args)
    finally:
        clock.unwrap()
        reader.DatasetReader._checked_columns = original
    return Run(wall, cpu, clock.seconds, clock.cpu_seconds, clock.by_name, len(read))


def collect(root: Path, episodes: int, seed: int) -> tuple:
    return ("collect", "--task", "pick_place", "--objects", "1", "--iter", 1, "--dataset", root,
            "--episodes", episodes, "--seed", seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--existing", default="50,200", help="episodes in the dataset before the collection")
    parser.add_argument("--new", type=int, default=10, help="episodes the timed collection appends")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    options = parser.parse_args()
    sizes = [int(n) for n in options.existing.split(",")]
    load_before = os.getloadavg()
    rows: dict[str, list[Run]] = {}
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        dipa(*collect(folder / "warm-up", 2, 0))  # imports, once for all rows
        for repeat in range(options.repeats):
            for existing in sizes:
                root = folder / f"pp-{existing}-{repeat}"
                dipa(*collect(root, existing, 0))
                copy = folder / f"copy-{existing}-{repeat}"
                shutil.copytree(root, copy)
                rows.setdefault(f"collect +{options.new} to {existing}", []).append(
                    timed(collect(root, options.new, 1), COLLECT_CHECKS))
                rows.setdefault(f"collect +{options.new} to {existing} (a copy)", []).append(
                    timed(collect(copy, options.new, 1), COLLECT_CHECKS))
        train = ("train", "--dataset", folder / f"pp-{max(sizes)}-0", "--iter", 1, "--seeds", 1, "--epochs",
                 options.epochs, "--device", "cpu")
        dipa(*train[:8], 1, "--device", "cpu")  # torch's imports
        rows[f"train {options.epochs} epochs on {max(sizes)}"] = [
            timed(train, TRAIN_CHECKS) for _ in range(options.repeats)]
    load_after = os.getloadavg()

    print(f"pick_place N=1, {options.repeats} repeats; load average (1, 5, 15 min) "
          f"{' '.join(f'{x:.2f}' for x in load_before)} before, {' '.join(f'{x:.2f}' for x in load_after)} after, "
          f"on {os.cpu_count()} cores")
    print(f"{'command':<36} {'wall s':>6} {'CPU s':>6} {'checks':>7} {'CPU share':>10} {'min-max':>12} "
          f"{'wall share':>10} {'read':>4}  of which (CPU ms)")
    for name, runs in rows.items():
        cpu_shares = [100 * r.checks_cpu / r.cpu for r in runs]
        parts = ", ".join(f"{n} {1000 * statistics.median(r.by_check.get(n, 0.0) for r in runs):.1f}"
                          for n in runs[0].by_check)
        print(f"{name:<36} {statistics.median(r.wall for r in runs):6.2f} "
              f"{statistics.median(r.cpu for r in runs):6.2f} "
              f"{statistics.median(r.checks_cpu for r in runs):7.4f} {statistics.median(cpu_shares):9.2f}% "
              f"{min(cpu_shares):5.2f}-{max(cpu_shares):5.2f}% "
              f"{statistics.median(100 * r.checks_wall / r.wall for r in runs):9.2f}% "
              f"{statistics.median(r.read for r in runs):4g}  {parts}")

if __name__ == "__main__":
    main()
