"""``dipa report``."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), help="Output folder [default: PATH/report; PATH/dipa/report for a dataset].")
def report(path: Path, out: Path | None):
    """Markdown and HTML report (with PNG figures) of an experiment folder or one dataset.

    Reads only what the commands stored: Σ histories, evaluations, rollouts, timings.

    \b
    Example:
      dipa report datasets/pick_place-study
    """
    from dipa_cli.report.document import write_report

    paths = write_report(path, out)
    click.echo(f"{paths['markdown']}\n{paths['html']}")
