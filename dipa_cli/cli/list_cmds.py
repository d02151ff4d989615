"""``dipa methods``, ``dipa tasks``, ``dipa operators``: what is available."""

from __future__ import annotations

import click


@click.command()
def methods():
    """The six methods and what each one does."""
    from dipa_cli.methods import METHODS, SIGMA_MASK_MEANINGS
    from dipa_cli.report.tables import format_table

    rows = [[m.name, "yes" if m.partial_automation else "-", "yes" if m.disturbance else "-", m.sigma_mask or "-",
             "per manual mode" if m.action_policy_per_mode else "one", m.summary] for m in METHODS.values()]
    click.echo(format_table(["method", "PA", "disturbance", "Σ mask", "action policy", "summary"], rows))
    click.echo("\nΣ masks (update-disturbance --mask, run --methods METHOD:MASK):")
    click.echo(format_table(["mask", "steps and what is compared"], [[k, v] for k, v in SIGMA_MASK_MEANINGS.items()]))


@click.command()
def tasks():
    """Installed tasks (entry points in the group ``dipa.tasks``)."""
    from dipa_cli.tasks.registry import available_tasks

    for name in available_tasks():
        click.echo(name)


@click.command()
def operators():
    """Installed operator backends (entry points in the group ``dipa.operators``)."""
    from dipa_cli.operators.registry import available_operators

    from dipa_cli.operators.human import KEY_HELP
    from dipa_cli.report.tables import format_table

    for name in available_operators():
        click.echo(name)
    click.echo("\nhuman: keys in MuJoCo's viewer (options: operator_id, rate_hz, wait, step, keys, events):")
    click.echo(format_table(["key", "command"], [list(row) for row in KEY_HELP]))
