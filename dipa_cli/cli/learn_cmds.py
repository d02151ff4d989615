"""``dipa train``, ``dipa update-disturbance``, ``dipa evaluate``."""

from __future__ import annotations

from pathlib import Path

import click

from dipa_cli import limits
from dipa_cli.cli.options import ITERATION, FiniteFloatRange, parse_task_options, task_options
from dipa_cli.methods import METHODS, SIGMA_MASKS

DATASET = click.option("--dataset", type=click.Path(path_type=Path), required=True, help="Dataset folder.")


@click.command()
@DATASET
@click.option("--iter", "iteration", type=ITERATION, required=True, help="Train on iterations 1..k.")
@click.option("--seeds", type=click.IntRange(1, limits.MAX_SEEDS), default=3, show_default=True,
              help="Number of training seeds.")
@click.option("--first-seed", type=click.IntRange(0, limits.MAX_SEED - limits.MAX_SEEDS), default=0, show_default=True)
@click.option("--epochs", type=click.IntRange(1, limits.MAX_EPOCHS), default=300, show_default=True,
              help="At most this many epochs.")
@click.option("--patience", type=click.IntRange(0, limits.MAX_EPOCHS), default=20, show_default=True,
              help="Early-stopping patience (epochs).")
@click.option("--hidden", default="64,64", show_default=True, help="Hidden layer widths.")
@click.option("--batch-size", type=click.IntRange(1, limits.MAX_BATCH_SIZE), default=256, show_default=True)
@click.option("--lr", type=FiniteFloatRange(0, 1e3, min_open=True), default=1e-3, show_default=True)
@click.option("--val-fraction", type=FiniteFloatRange(0, 1, max_open=True), default=0.2, show_default=True,
              help="Share of episodes held out for early stopping.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--method", type=click.Choice(list(METHODS)), help="Default: the dataset's method.")
@click.option("--successful-only", is_flag=True,
              help="Leave out failed demonstrations (episodes recorded with success false).")
def train(dataset, iteration, seeds, first_seed, epochs, patience, hidden, batch_size, lr, val_fraction, device,
          method, successful_only):
    """Train the action and mode-switching policies on iterations 1..k.

    Action policy: manual steps only, clean action as the label (one network for all manual
    modes, one per manual mode for s-dipa-minus). Mode policy: a classifier over modes on
    every step. Without partial automation: one policy on every step. The seeds' checkpoints
    (safetensors + JSON) become iteration k's checkpoint set in
    <dataset>/dipa/policies/iter-<k>/ once all are written, replacing the previous set; a
    training that fails or is interrupted leaves the previous set as it was.

    \b
    Example:
      dipa train --dataset datasets/pick_place-dipa-n1 --iter 1 --seeds 3
    """
    from dipa_cli.loop.steps import TrainIterationConfig, train_iteration

    try:
        widths = tuple(int(h) for h in hidden.split(","))
    except ValueError:
        raise click.BadParameter(f"{hidden!r} is not a comma-separated list of integers",
                                 param_hint="--hidden") from None
    if len(widths) > limits.MAX_LAYERS or not all(1 <= w <= limits.MAX_LAYER_WIDTH for w in widths):
        raise click.BadParameter(f"{hidden!r}: up to {limits.MAX_LAYERS} widths, each from 1 to "
                                 f"{limits.MAX_LAYER_WIDTH}", param_hint="--hidden")
    config = TrainIterationConfig(dataset=dataset, iteration=iteration, seeds=seeds, first_seed=first_seed,
                                  method=method, train=dict(epochs=epochs, patience=patience, hidden=widths,
                                                            batch_size=batch_size, lr=lr,
                                                            val_fraction=val_fraction, device=device),
                                  successful_only=successful_only)

    def report(result):
        nets = ", ".join(f"{name}: {fit.epochs_run} epochs (best {fit.best_epoch}, val "
                         f"{'-' if fit.best_val_loss is None else f'{fit.best_val_loss:.4g}'})"
                         for name, fit in result.networks.items())
        click.echo(f"seed {result.seed}: {nets} [{result.seconds:.1f} s, {result.device}]")

    results = train_iteration(config, progress=report)
    click.echo(f"trained {len(results)} seed(s) on iterations 1..{iteration}: {results[0].out_dir.parent}")


@click.command(name="update-disturbance")
@DATASET
@click.option("--iter", "iteration", type=ITERATION, required=True,
              help="Use iteration k's policies and data; writes Σ_{k+1}.")
@click.option("--mask", type=click.Choice(list(SIGMA_MASKS)),
              help="Steps Σ averages over and what it compares [default: the method's: dipa predicted-manual "
                   "(the paper's), dipa-minus demonstrated, dart all]; see `dipa methods`.")
@click.option("--full-covariance", is_flag=True, help="A full covariance instead of per-dimension variances.")
@click.option("--held-out", is_flag=True, help="Cross-fit by episode instead of the paper's in-sample estimate.")
@click.option("--folds", type=click.IntRange(2, limits.MAX_EPISODES), default=5, show_default=True,
              help="Folds for --held-out.")
@click.option("--free-modes", is_flag=True, help="Predict modes by free arg-max instead of the cycle-bound rule.")
def update_disturbance(dataset, iteration, mask, full_covariance, held_out, folds, free_modes):
    """Estimate Σ_{k+1} from the iteration-k policies' errors and record it.

    Σ = mean over the masked steps of (â − a*)², where â is what the learned system does there
    and a* the operator's action: for dipa (predicted-manual, the paper's) on the steps the
    mode policy predicts manual, the operator's manual action in that mode — recorded where the
    operator was in it, else asked of the operator (a scripted one answers from the state; a
    step nobody can answer is left out and counted). The split into action-error and
    mode-error parts, the timing slips and Σ per action dimension are recorded with it.
    """
    from dipa_cli.loop.steps import DisturbanceConfig, update_disturbance_iteration
    from dipa_cli.report.tables import format_vector

    est = update_disturbance_iteration(DisturbanceConfig(dataset=dataset, iteration=iteration, mask=mask,
                                                         full_covariance=full_covariance, held_out=held_out,
                                                         folds=folds, constrained=not free_modes))
    click.echo(f"Σ_{iteration + 1} = {format_vector(est.sigma)}  ({est.mask} mask, {est.steps} steps, "
               f"{est.mode_error_steps} with a wrong mode, {est.timing_slip_steps} of them timing slips)")
    click.echo(f"  action-error part {format_vector(est.action_error_part)}")
    click.echo(f"  mode-error part   {format_vector(est.mode_error_part)}")
    targets = est.targets
    click.echo(f"  targets: {targets['recorded']} recorded, {targets['queried']} asked of the operator"
               + (f", {targets['fallback']} left out (the operator could not say)" if targets["fallback"] else ""))


@click.command()
@DATASET
@click.option("--iter", "iteration", type=ITERATION, required=True, help="Evaluate the iteration-k policies.")
@click.option("--episodes", type=click.IntRange(1, limits.MAX_EPISODES), default=10, show_default=True,
              help="Test episodes per training seed.")
@task_options
@click.option("--free-modes", is_flag=True, help="Unconstrained mode decoding (arg-max over all modes).")
@click.option("--seed", type=click.IntRange(0, limits.MAX_SEED), default=0, show_default=True,
              help="Root seed of the test episodes.")
@click.option("--workers", type=click.IntRange(1, limits.MAX_WORKERS), help="Worker processes [default: CPU count].")
@click.option("--name", help="Name of the stored evaluation, a plain folder name [default: from the options].")
@click.option("--stall-steps", type=click.IntRange(0, limits.MAX_EPISODE_FRAMES), default=10, show_default=True,
              help="End an episode as failed after this many steps without motion or mode change; 0: never.")
def evaluate(dataset, iteration, episodes, objects, threshold, extra_options, free_modes, seed, workers, name,
             stall_steps):
    """Run the learned system alone on held-out seeds and store metrics and rollouts.

    The mode policy picks the mode (bound to the task's cycle unless --free-modes), the action
    policy acts in manual modes, the automatic policy in automatic ones; no operator, no
    disturbance. --objects/--threshold evaluate under another configuration than collected.
    """
    from dipa_cli.cli.collect_cmd import ProgressLine
    from dipa_cli.rollout.evaluate import EvaluateConfig
    from dipa_cli.rollout.evaluate import evaluate as run_evaluate

    config = EvaluateConfig(dataset=dataset, iteration=iteration, episodes=episodes,
                            task_options=parse_task_options(objects, threshold, extra_options),
                            constrained=not free_modes, seed=seed, workers=workers, name=name,
                            stall_steps=stall_steps)

    with ProgressLine(None, f"evaluate iter {iteration}") as bar:
        m = run_evaluate(config, progress=bar.result_done)
    click.echo(f"success {m['success_rate']:.0%} ± {m['success_rate_std']:.0%} over seeds "
               f"{m['training_seeds']} ({m['episodes']} episodes); steps to success "
               f"{'-' if m['steps_to_success'] is None else round(m['steps_to_success'])}; "
               f"mode switches {m['mode_switches']:.1f}")
    click.echo(f"first switch the scripted operator would not have made: {m['episodes_with_wrong_switch']} "
               f"episodes {m['first_wrong_switches'] or ''}; in the {m['failed_episodes']} failed episodes: "
               f"{m['failed_with_wrong_switch']} {m['first_wrong_switches_in_failures'] or ''}")
    if m["stalled_episodes"]:
        click.echo(f"{m['stalled_episodes']} episodes ended early, standing still for {stall_steps} steps")
    click.echo(f"stored in {m['stored_in']}")
