"""``dipa report``."""

from __future__ import annotations

from pathlib import Path

import click

from dipa_cli.errors import DipaError

PATH = click.Path(path_type=Path)


@click.command()
@click.option("--experiment", type=PATH, help="Experiment folder of `dipa run` (its runs are datasets).")
@click.option("--dataset", type=PATH, help="One dataset folder, instead of an experiment.")
@click.option("--out", type=PATH,
              help="Output folder [default: EXPERIMENT/report; DATASET/dipa/report for a dataset].")
def report(experiment: Path | None, dataset: Path | None, out: Path | None):
    """Report on an experiment or a dataset.

    Reads only what the commands stored: Σ histories, evaluations, rollouts, timings. Writes
    report.md, report.html (Markdown and HTML) and PNG figures, and prints the summary table.

    \b
    Examples:
      dipa report --experiment datasets/pick_place-study
      dipa report --dataset datasets/pick_place-dipa-n1
    """
    from dipa_cli.report.document import write_report

    if (experiment is None) == (dataset is None):
        raise DipaError("give one of --experiment and --dataset")
    path = experiment or dataset
    paths = write_report(path, out)
    click.echo(f"{paths['markdown']}\n{paths['html']}")
    show_summary(path)


def show_summary(path: Path) -> None:
    """The report's headline table (one row per method and task variant) on stdout."""
    from dipa_cli.report.document import SUMMARY_HEADER, summary_rows
    from dipa_cli.report.results import load_results
    from dipa_cli.report.tables import format_table

    runs, _ = load_results(path)
    click.echo(format_table(SUMMARY_HEADER, summary_rows(runs)))
