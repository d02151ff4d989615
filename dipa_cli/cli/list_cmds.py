"""``dipa methods``, ``dipa tasks``, ``dipa operators``: what is available."""

from __future__ import annotations

import click


@click.command()
def methods():
    """The methods and what each one does.

    \b
    Example:
      dipa methods
    """
    from dipa_cli.methods import METHODS, SIGMA_MASK_MEANINGS
    from dipa_cli.report.tables import format_table

    rows = [[m.name, "yes" if m.partial_automation else "-", "yes" if m.disturbance else "-", m.sigma_mask or "-",
             "per manual mode" if m.action_policy_per_mode else "one",
             f"margin {m.takeover.margin:g}, hand back after {m.takeover.handback_steps}" if m.takeover else "-",
             m.summary] for m in METHODS.values()]
    click.echo(format_table(["method", "PA", "disturbance", "Σ mask", "action policy", "takeover", "summary"], rows))
    click.echo("\nΣ masks (update-disturbance --mask, run --methods METHOD:MASK):")
    click.echo(format_table(["mask", "steps and what is compared"], [[k, v] for k, v in SIGMA_MASK_MEANINGS.items()]))


def _summary(cls) -> str:
    """The first sentence of ``cls``'s docstring."""
    import re

    paragraph = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()).replace("``", "")
    return re.split(r"\.\s+(?=[A-Z])|; see ", paragraph)[0].rstrip(".")


def _options(cls, skip: int = 0) -> str:
    """``name=default`` for each keyword of ``cls``'s constructor after the first ``skip``."""
    import inspect

    params = list(inspect.signature(cls).parameters.values())[skip:]
    return ", ".join(p.name if p.default is inspect.Parameter.empty else f"{p.name}={p.default!r}"
                     for p in params) or "-"


@click.command()
def tasks():
    """Installed tasks: options, modes and mode cycle.

    Tasks come from the entry-point group ``dipa.tasks``; options are set with
    --objects, --threshold and --option KEY=VALUE. Manual modes are marked *.

    \b
    Example:
      dipa tasks
    """
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import available_tasks, load_task, task_class

    for name in available_tasks():
        try:
            task = load_task(name)
        except TaskConfigError:  # declared by a file: nothing to show without one
            click.echo(f"{name}: {_summary(task_class(name))}")
            click.echo("  options  declared in a file: a task file or a rules file (docs/robots.md)")
            continue
        modes = {m.id: m.name + ("*" if m.manual else "") for m in task.modes}
        click.echo(f"{name}: {_summary(type(task))}")
        click.echo(f"  options  {_options(type(task))}")
        click.echo(f"  modes    {', '.join(f'{i} {n}' for i, n in modes.items())}")
        click.echo(f"  cycle    {' → '.join(modes[m] for m in task.cycle)} → (again)")
        actions = ", ".join(f"{a} [{u}]" if u else a for a, u in zip(task.action_names, task.action_units))
        click.echo(f"  actions  {actions} at {task.fps} fps, at most {task.max_steps} steps")
        if task.cameras:
            click.echo(f"  cameras  {', '.join(task.cameras)} (dipa collect --camera)")


@click.command()
def operators():
    """Installed operator backends and their options.

    Backends come from the entry-point group ``dipa.operators``; options are set with
    `dipa collect --operator-option KEY=VALUE`.

    \b
    Example:
      dipa operators
    """
    from dipa_cli.operators.human import KEY_HELP
    from dipa_cli.operators.registry import available_operators, operator_class
    from dipa_cli.report.tables import format_table

    for name in available_operators():
        cls = operator_class(name)
        click.echo(f"{name}: {_summary(cls)}")
        click.echo(f"  options  {_options(cls, skip=1)}")
    click.echo("\nhuman: keys in MuJoCo's viewer:")
    click.echo(format_table(["key", "command"], [list(row) for row in KEY_HELP]))
