"""The takeover study's comparisons (docs/learning.md, "The takeover study at N = 3"), decided by
the interval of the difference of final success, with the resolving pick-and-place study's
BCPA and DIPA cells at N = 3.

    python benchmarks/takeover_comparison.py [datasets/takeover-study] [datasets/pick_place-study]
"""

from __future__ import annotations

import sys
from pathlib import Path

from dipa_cli.report import intervals
from dipa_cli.report.claims import Cell, final_successes
from dipa_cli.report.results import load_results

COMPARISONS = [("hg-dipa", "bcpa"), ("hg-dipa", "dipa"), ("dipa", "hg-dipa"), ("hg-dipa-disturbed", "hg-dipa")]


def main() -> None:
    takeover, resolving = (Path(a) for a in
                           (sys.argv[1:] + ["datasets/takeover-study", "datasets/pick_place-study"])[:2])
    runs = load_results(takeover)[0] + load_results(resolving)[0]
    cells = {}
    for method in {m for pair in COMPARISONS for m in pair}:
        cells[method] = [v for r in runs if Cell(method, 3).holds(r) and (v := final_successes(r)) is not None]
        iv = intervals.interval(cells[method])
        print(f"{method:<18} {iv.format(100, 0, ' %')}")
    for greater, lesser in COMPARISONS:
        c = intervals.compare(cells[greater], cells[lesser])
        print(f"{greater} > {lesser}: difference {c.difference.format(100, 0, ' %')} -> {c.verdict}")


if __name__ == "__main__":
    main()
