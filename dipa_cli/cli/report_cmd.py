"""``dipa report``."""

from __future__ import annotations

import textwrap
from pathlib import Path

import click

from dipa_cli.errors import DipaError

PATH = click.Path(path_type=Path)


@click.command()
@click.option("--experiment", type=PATH, help="Experiment folder of `dipa run` (its runs are datasets).")
@click.option("--dataset", type=PATH, help="One dataset folder, instead of an experiment.")
@click.option("--out", type=PATH,
              help="Output folder: a new or empty one, or one holding an earlier report (its report.md); "
                   "any other folder is refused [default: EXPERIMENT/report; DATASET/dipa/report for a dataset].")
def report(experiment: Path | None, dataset: Path | None, out: Path | None):
    """Report on an experiment or a dataset.

    Reads only what the commands stored: Σ histories, evaluations, rollouts, timings. Writes
    report.md, report.html (Markdown and HTML), report.pdf (printed by headless Chromium where
    there is one, else the figures) and PNG figures, and prints the summary table.

    \b
    Examples:
      dipa report --experiment datasets/pick_place-study
      dipa report --dataset datasets/pick_place-dipa-n1
    """
    from dipa_cli.report.document import write_report

    if (experiment is None) == (dataset is None):
        raise DipaError("give one of --experiment and --dataset")
    path = experiment or dataset
    paths = write_report(path, out, pdf=True)
    click.echo(f"{paths['markdown']}\n{paths['html']}" + (f" and {paths['pdf']}" if "pdf" in paths else ""))
    show_summary(path)


TERMINAL_WIDTH = 100
SUMMARY_COLUMNS = ["method", "variant", "runs", "final success % [95 % interval]", "wall s/run", "manual steps/ep",
                   "episodes with a wrong switch % [95 % interval]", "test mode switches per episode [95 % interval]",
                   "free decoding %", "Σ mask", "frames/run"]
"""The summary's columns on a terminal, by priority: as many as fit ``TERMINAL_WIDTH``."""


def show_summary(path: Path) -> None:
    """The report's headline table (one row per method and task variant) on stdout, in at most
    ``TERMINAL_WIDTH`` columns: the variant's parts that differ between rows (all of it when
    none do), the intervals without their counts (the report has those), and of the columns of
    ``SUMMARY_COLUMNS`` that say something, those that fit, in that order."""
    import re

    from dipa_cli.report.document import SUMMARY_HEADER, summary_rows, zero_success_notes
    from dipa_cli.report.results import load_results
    from dipa_cli.report.tables import format_table

    runs, _ = load_results(path)
    rows = [[re.sub(r" \(\d+ runs?, \d+ episodes?\)$", "", cell) for cell in row] for row in summary_rows(runs)]
    at = SUMMARY_HEADER.index("variant")
    parts = [row[at].split(", ") for row in rows]
    shared = set.intersection(*map(set, parts))
    if any(len(variant) > len(shared) for variant in parts):
        for row, variant in zip(rows, parts):
            row[at] = ", ".join(p for p in variant if p not in shared)
    chosen: list[int] = []
    for name in SUMMARY_COLUMNS:
        column = SUMMARY_HEADER.index(name)
        if all(row[column] == "-" for row in rows):
            continue
        trial = sorted(chosen + [column])
        table = format_table([SUMMARY_HEADER[i] for i in trial], [[row[i] for i in trial] for row in rows])
        if name in ("method", "runs") or max(map(len, table.splitlines())) <= TERMINAL_WIDTH:
            chosen = trial
    click.echo(format_table([SUMMARY_HEADER[i] for i in chosen], [[row[i] for i in chosen] for row in rows]))
    for note in zero_success_notes(runs):
        click.echo(textwrap.fill(note, TERMINAL_WIDTH, subsequent_indent="  "))
