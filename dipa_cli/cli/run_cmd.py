"""``dipa run`` and ``dipa demo``."""

from __future__ import annotations

import json
from pathlib import Path

import click

from dipa_cli.errors import DipaError


def _int_list(value: str | None, what: str) -> list[int] | None:
    if value is None:
        return None
    try:
        return [int(v) for v in value.split(",")]
    except ValueError:
        raise DipaError(f"{what} must be a comma-separated list of integers, got {value!r}") from None


@click.command()
@click.option("--task", required=True, help="Task name.")
@click.option("--methods", default="dipa,dipa-minus,s-dipa-minus,bcpa,dart,bc", show_default=True,
              help="Comma-separated methods; METHOD:MASK runs a method with another Σ mask (dipa:union-recorded).")
@click.option("--iters", type=int, default=5, show_default=True, help="DIPA iterations K.")
@click.option("--episodes", type=int, default=10, show_default=True, help="Episodes collected per iteration.")
@click.option("--seeds", type=int, default=3, show_default=True, help="Runs (datasets) per method and variant.")
@click.option("--first-seed", type=int, default=0, show_default=True)
@click.option("--objects", help="Pick-and-place: comma-separated N values, e.g. 1,2,3.")
@click.option("--threshold", help="Pick-and-place: comma-separated thresholds, e.g. xl,xm,xs.")
@click.option("--option", "grid_options", multiple=True, metavar="KEY=V1,V2",
              help="Any other task option and its values (repeatable; values parsed as JSON when they can be).")
@click.option("--test-episodes", type=int, default=10, show_default=True, help="Evaluation episodes per iteration.")
@click.option("--final-test-episodes", type=int,
              help="Evaluation episodes at the last iteration, the one the report compares [default: --test-episodes].")
@click.option("--decoding", default="constrained", show_default=True,
              help="Mode decodings to evaluate: constrained, free or constrained,free.")
@click.option("--epochs", type=int, default=300, show_default=True)
@click.option("--patience", type=int, default=20, show_default=True)
@click.option("--stall-steps", type=int, default=10, show_default=True,
              help="Evaluation ends an episode as failed after this many steps without motion; 0: never.")
@click.option("--out", type=click.Path(path_type=Path), help="Experiment folder [default: datasets/<task>-study].")
@click.option("--workers", type=int, help="Parallel runs [default: CPU count].")
def run(task, methods, iters, episodes, seeds, first_seed, objects, threshold, grid_options, test_episodes,
        final_test_episodes, decoding, epochs, patience, stall_steps, out, workers):
    """Run Alg. 1 for every (method, task variant, seed); resumable and parallel.

    For each run: collect iteration k with Σ_k, train on 1..k, estimate Σ_{k+1}, evaluate
    iteration k's policies. Each run is a normal dipa dataset under the experiment folder.
    Killed and started again, it continues where it stopped.

    \b
    Example:
      dipa run --task pick_place --methods dipa,bc --iters 5 --episodes 10 --seeds 3 --objects 1,2,3
    """
    from dipa_cli.loop.run import RunConfig, parse_methods

    grid = {}
    if objects:
        grid["n_objects"] = _int_list(objects, "--objects")
    if threshold:
        grid["threshold"] = [t.strip() for t in threshold.split(",")]
    for item in grid_options:
        key, sep, values = item.partition("=")
        if not sep:
            raise click.BadParameter(f"{item!r} is not KEY=V1,V2", param_hint="--option")
        parsed = []
        for v in values.split(","):
            try:
                parsed.append(json.loads(v))
            except json.JSONDecodeError:
                parsed.append(v)
        grid[key] = parsed
    config = RunConfig(task=task, methods=parse_methods(methods), out=out or Path("datasets") / f"{task}-study",
                       iterations=iters, episodes=episodes, seeds=seeds, first_seed=first_seed, task_grid=grid,
                       test_episodes=test_episodes, final_test_episodes=final_test_episodes, decodings=[d.strip() for d in decoding.split(",")],
                       train={"epochs": epochs, "patience": patience}, stall_steps=stall_steps, workers=workers)
    summary = run_and_show(config)
    click.echo(f"{config.out}: {summary['runs']} runs, {summary['wall_seconds']:.0f} s wall "
               f"({', '.join(f'{k} {v:.0f} s' for k, v in summary['step_seconds'].items())} of worker time)")


def run_and_show(config) -> dict:
    """Run the experiment with a progress bar on stderr; the bar appears with the first
    progress report, so a refused configuration prints only its error."""
    from tqdm import tqdm

    from dipa_cli.loop.run import run_experiment

    bar = None

    def progress(message: str, done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, desc="dipa run", unit="step", dynamic_ncols=True)
        bar.total = total
        bar.n = done
        bar.set_postfix_str(message[-60:])
        bar.refresh()

    try:
        return run_experiment(config, progress=progress)
    finally:
        if bar is not None:
            bar.close()


@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("datasets/demo"), show_default=True,
              help="Experiment folder.")
@click.option("--workers", type=int, help="Parallel runs [default: CPU count].")
def demo(out: Path, workers: int | None):
    """A small DIPA-vs-BC study on pick-and-place (N = 1), ending in a report.

    Two methods, three iterations of eight episodes, one seed each, with the operator at the
    fast pace (episodes about a third of the paper's length): about a minute on two cores.
    The same as:

    \b
      dipa run --task pick_place --methods dipa,bc --iters 3 --episodes 8 --seeds 1 \\
               --objects 1 --option pace=fast --test-episodes 8 --out datasets/demo
      dipa report datasets/demo
    """
    from dipa_cli.loop.run import RunConfig
    from dipa_cli.report.document import write_report

    config = RunConfig(task="pick_place", methods=["dipa", "bc"], out=out, iterations=3, episodes=8, seeds=1,
                       task_grid={"n_objects": [1], "pace": ["fast"]}, test_episodes=8,
                       train={"epochs": 300, "patience": 20}, workers=workers)
    summary = run_and_show(config)
    paths = write_report(out)
    click.echo(f"{out}: {summary['runs']} runs in {summary['wall_seconds']:.0f} s")
    click.echo(f"report: {paths['markdown']} and {paths['html']}")
