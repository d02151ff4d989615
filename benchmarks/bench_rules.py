"""The dataset rules' share of `dipa collect` and `dipa train` time.

A collection appending to a dataset reads and checks every data file already there before it
appends (``DatasetReader.check_frames``), and checks each new episode (``_check_episode``);
training checks each data file it reads (``rules.column_problems``, ``frame_problems``,
``episode_problems``). This times the commands in-process and the rule calls inside them, and
prints each command's total, the checks' time and their share side by side:

    PYTHONPATH=$PWD python benchmarks/bench_rules.py [--existing 200] [--new 10] [--epochs 20]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import reader, rules, writer


class Clock:
    """Wraps functions so that the time spent in them (outermost calls only) adds up."""

    def __init__(self):
        self.seconds = 0.0
        self.by_name: dict[str, float] = {}
        self._depth = 0
        self._restore = []

    def wrap(self, owner, name: str) -> None:
        original = getattr(owner, name)

        def timed(*args, **kwargs):
            self._depth += 1
            started = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self._depth -= 1
                if self._depth == 0:
                    spent = time.perf_counter() - started
                    self.seconds += spent
                    self.by_name[name] = self.by_name.get(name, 0.0) + spent

        setattr(owner, name, timed)
        self._restore.append((owner, name, original))

    def unwrap(self) -> None:
        for owner, name, original in reversed(self._restore):
            setattr(owner, name, original)
        self._restore.clear()


def dipa(*args) -> float:
    started = time.perf_counter()
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--existing", type=int, default=200, help="episodes in the dataset before the collection")
    parser.add_argument("--new", type=int, default=10, help="episodes the timed collection appends")
    parser.add_argument("--epochs", type=int, default=20)
    options = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder) / "pp"
        collect = ("collect", "--task", "pick_place", "--objects", "1", "--iter", 1, "--dataset", root)
        dipa(*collect, "--episodes", options.existing, "--seed", 0)

        rows = []
        for name, args, wrapped in [
            ("collect", (*collect, "--episodes", options.new, "--seed", 1),
             [(reader.DatasetReader, "check_frames"), (writer.DatasetWriter, "_check_episode")]),
            ("train", ("train", "--dataset", root, "--iter", 1, "--seeds", 1, "--epochs", options.epochs,
                       "--device", "cpu"),
             [(rules, "column_problems"), (rules, "frame_problems"), (rules, "episode_problems")]),
        ]:
            clock = Clock()
            for owner, attribute in wrapped:
                clock.wrap(owner, attribute)
            try:
                total = dipa(*args)
            finally:
                clock.unwrap()
            rows.append((name, total, clock.seconds, clock.by_name))

    print(f"dataset: pick_place N=1, {options.existing} episodes; collect appends {options.new}, "
          f"train {options.epochs} epochs, 1 seed")
    print(f"{'command':<8} {'total s':>9} {'checks s':>9} {'share':>7}  of which")
    for name, total, checks, by_name in rows:
        parts = ", ".join(f"{n} {s:.3f} s" for n, s in by_name.items())
        print(f"{name:<8} {total:9.2f} {checks:9.3f} {100 * checks / total:6.2f}%  {parts}")


if __name__ == "__main__":
    main()
