"""``dipa run`` and ``dipa demo``."""

from __future__ import annotations

from pathlib import Path

import click

from dipa_cli import limits
from dipa_cli.cli.options import TaskOptionsCommand, decoding_option, parse_task_grid, task_grid_options
from dipa_cli.cli.report_cmd import show_summary


@click.command(cls=TaskOptionsCommand)
@click.option("--task", required=True, help="Task name, e.g. pick_place or reach (see `dipa tasks`).")
@click.option("--methods", default="dipa,dipa-minus,s-dipa-minus,bcpa,dart,bc", show_default=True,
              help="Comma-separated methods; METHOD:PART[:PART] runs a method with another Σ mask "
                   "(dipa:union-recorded), o^R decoding (dipa:own-previous, dipa:free) or estimate "
                   "(dipa:held-out), or several (dipa:own-previous:held-out).")
@click.option("--iterations", type=int, default=5, show_default=True, help="DIPA iterations K of each run.")
@click.option("--episodes", type=int, default=10, show_default=True, help="Episodes collected per iteration.")
@click.option("--runs", type=click.IntRange(1, limits.MAX_SEEDS), default=3, show_default=True,
              help="Runs (datasets) per method and task variant, each with its own seed.")
@click.option("--first-seed", type=int, default=0, show_default=True,
              help="Seed of the first run (its collection and training seed); the runs' seeds are consecutive.")
@task_grid_options
@click.option("--test-episodes", type=int, default=10, show_default=True,
              help="Evaluation episodes per iteration.")
@click.option("--final-test-episodes", type=int,
              help="Evaluation episodes at the last iteration, the one the report compares [default: --test-episodes].")
@decoding_option(multiple=True)
@click.option("--epochs", type=int, default=300, show_default=True, help="At most this many training epochs.")
@click.option("--patience", type=int, default=20, show_default=True, help="Early-stopping patience (epochs).")
@click.option("--stall-steps", type=int, default=10, show_default=True,
              help="Evaluation ends an episode as failed after this many steps without motion; 0: never.")
@click.option("--takeover-margin", type=float,
              help="Takeover methods: the largest difference per action dimension, in the action's units, between "
                   "the learned and the operator's manual action let pass [default: 0.25].")
@click.option("--handback-steps", type=int,
              help="Takeover methods: consecutive agreeing steps after which the operator hands back [default: 5].")
@click.option("--out", type=click.Path(path_type=Path), help="Experiment folder [default: datasets/<task>-study].")
@click.option("--workers", type=int, help="Parallel runs [default: CPU count].")
@click.option("--stack", type=int, default=10, show_default=True,
              help="Runs of one cell that go through their steps together and train as one stack "
                   "(same results as alone); 1: each run alone.")
@click.option("--cluster", metavar="ray|ray://HOST:PORT",
              help="Run the steps on a Ray cluster: ray (the one RAY_ADDRESS names, else this machine's) or "
                   "ray://HOST:PORT; needs pip install 'dipa[ray]' (see docs/cluster.md).")
@click.option("--shared-fs", is_flag=True,
              help="With --cluster: every node sees --out at the same path, so steps write in place "
                   "instead of sending files.")
@click.option("--preregistered", type=click.Path(path_type=Path, exists=True, dir_okay=False),
              help="A pre-registered protocol (JSON: settings, code, comparisons): every difference from it is "
                   "recorded in OUT/protocol.json, printed and shown in the report, which decides its comparisons.")
@click.option("--dry-run", is_flag=True,
              help="Print the grid, its steps and their expected time (from the study's own step records where "
                   "it has any), and write nothing.")
def run(task, methods, iterations, episodes, runs, first_seed, task_flags, extra_options, test_episodes,
        final_test_episodes, decoding, epochs, patience, stall_steps, takeover_margin, handback_steps, out, workers,
        stack, cluster, shared_fs, preregistered, dry_run):
    """Run Algorithm 1 for methods × variants × runs.

    Every method, task variant and run seed gets one run. For each run: collect iteration k
    with Σ_k, train on 1..k, estimate Σ_{k+1}, evaluate iteration k's policies. Each run is a
    normal dipa dataset under the experiment folder.
    Killed and started again, it continues where it stopped; runs go in parallel, on local
    processes or, with --cluster, as Ray tasks on a cluster (docs/cluster.md). Every start
    adds its protocol (code commit, settings, command line, time) to OUT/protocol.json. Ends
    with the summary table of `dipa report`.

    \b
    Example:
      dipa run --task pick_place --methods dipa,bc --iterations 5 --episodes 10 --runs 3 \\
               --objects 1 --objects 2 --objects 3
    """
    from dipa_cli.loop.plan import RunConfig, parse_methods

    config = RunConfig(task=task, methods=parse_methods(methods), out=out or Path("datasets") / f"{task}-study",
                       iterations=iterations, episodes=episodes, seeds=runs, first_seed=first_seed,
                       task_grid=parse_task_grid(task_flags, extra_options), test_episodes=test_episodes,
                       final_test_episodes=final_test_episodes, decodings=list(decoding),
                       train={"epochs": epochs, "patience": patience}, stall_steps=stall_steps,
                       takeover={k: v for k, v in (("margin", takeover_margin), ("handback_steps", handback_steps))
                                 if v is not None},
                       workers=workers, stack=stack, cluster=cluster, shared_filesystem=shared_fs)
    if dry_run:
        from dipa_cli.loop.estimate import estimate_study

        show_estimate(estimate_study(config))
        return
    summary = run_and_show(config, preregistered)
    if preregistered is not None:
        differences = summary["protocol_differences"]
        click.echo(f"differences from the pre-registered protocol {preregistered}: "
                   + ("; ".join(differences) if differences else "none"))
    click.echo(f"{config.out}: {summary['runs']} runs, {summary['wall_seconds']:.0f} s wall "
               f"({', '.join(f'{k} {v:.0f} s' for k, v in summary['step_seconds'].items())} of worker time)")
    if summary.get("nodes"):
        click.echo("steps per node: " + ", ".join(f"{node} {n}" for node, n in summary["nodes"].items()))
    show_summary(config.out)


def show_estimate(estimate) -> None:
    from dipa_cli.loop.run import STEPS
    from dipa_cli.report.tables import format_table

    rows = [[cell.method, ", ".join(f"{k}={v}" for k, v in sorted(cell.task_options.items())) or "-", cell.runs,
             cell.steps, sum(cell.to_do.values()), duration(cell.seconds), cell.source] for cell in estimate.cells]
    click.echo(f"{estimate.out} (dry run: nothing written)")
    click.echo(format_table(["method", "task options", "runs", "steps", "to do", "expected", "per-step times from"],
                            rows))
    to_do = estimate.to_do
    click.echo(f"{estimate.steps} steps, {sum(to_do.values())} to do ("
               + ", ".join(f"{to_do[step]} {step}" for step in STEPS) + f"): about {duration(estimate.wall_seconds)} "
               f"on {estimate.workers} worker(s) ({duration(estimate.worker_seconds)} of worker time)")


def duration(seconds: float) -> str:
    """Seconds as a person reads them: 45 s, 12 min, 3.4 h."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def shorten(text: str, width: int) -> str:
    """``text`` in at most ``width`` characters, cut in the middle: a step's message begins with
    its run (task and method) and ends with its iteration and step, both worth keeping."""
    if len(text) <= width:
        return text
    head = (width - 1) // 2
    return text[:head] + "…" + text[len(text) - (width - 1 - head):]


def run_and_show(config, preregistered: Path | None = None) -> dict:
    """Run the experiment with a progress bar on stderr; the bar appears with the first
    progress report, so a refused configuration prints only its error."""
    from dipa_cli.cli.progress import ProgressBar
    from dipa_cli.loop.run import run_experiment

    bar = None

    def progress(message: str, done: int, total: int) -> None:
        nonlocal bar
        if bar is None:  # the steps a resumed study had done are not counted as speed
            bar = ProgressBar(total=total, initial=done, desc="dipa run", unit="step")
        bar.total = total
        bar.n = done
        bar.set_postfix_str(shorten(message, 60))
        bar.refresh()

    try:
        return run_experiment(config, progress=progress, preregistered=preregistered)
    finally:
        if bar is not None:
            bar.close()


@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("datasets/demo"), show_default=True,
              help="Experiment folder.")
@click.option("--workers", type=int, help="Parallel runs [default: CPU count].")
def demo(out: Path, workers: int | None):
    """A one-minute DIPA-vs-BC study, with its report.

    On pick-and-place (N = 1): two methods, three iterations of eight episodes, one run
    each, with the operator at the fast pace (episodes about a third of the paper's
    length): about a minute on two cores. The same as the run and report below.

    \b
    Example:
      dipa demo --out datasets/demo
      # the same as:
      dipa run --task pick_place --methods dipa,bc --iterations 3 --episodes 8 --runs 1 \\
               --objects 1 --option pace=fast --test-episodes 8 --out datasets/demo
      dipa report --experiment datasets/demo
    """
    from dipa_cli.loop.plan import RunConfig
    from dipa_cli.report.document import write_report

    config = RunConfig(task="pick_place", methods=["dipa", "bc"], out=out, iterations=3, episodes=8, seeds=1,
                       task_grid={"n_objects": [1], "pace": ["fast"]}, test_episodes=8,
                       train={"epochs": 300, "patience": 20}, workers=workers)
    summary = run_and_show(config)
    paths = write_report(out, pdf=True)
    click.echo(f"{out}: {summary['runs']} runs in {summary['wall_seconds']:.0f} s")
    click.echo(f"report: {paths['markdown']}, {paths['html']}" + (f" and {paths['pdf']}" if "pdf" in paths else ""))
    show_summary(out)
