"""``dipa train``, ``dipa update-disturbance``, ``dipa evaluate``."""

from __future__ import annotations

from pathlib import Path

import click

from dipa_cli import limits
from dipa_cli.cli.options import (
    ITERATION,
    FiniteFloatRange,
    TaskOptionsCommand,
    decoding_option,
    parse_task_options,
    task_options,
)
from dipa_cli.methods import DEFAULT_OR_DECODING, METHODS, OR_DECODINGS, SIGMA_MASKS


def _dataset_folder(ctx, param, value: Path) -> Path:
    """What ``--dataset`` names is checked before torch is imported: a folder that is no dataset
    (``/``, a file) is refused in a second, not after the imports."""
    from dipa_cli.dataset import check_is_dipa_dataset

    check_is_dipa_dataset(value)
    return value


DATASET = click.option("--dataset", type=click.Path(path_type=Path), required=True, callback=_dataset_folder,
                       help="Dataset folder.")


@click.command()
@DATASET
@click.option("--iter", "iteration", type=ITERATION, required=True, help="Train on iterations 1..k.")
@click.option("--seeds", type=click.IntRange(1, limits.MAX_SEEDS), default=3, show_default=True,
              help="Number of training seeds.")
@click.option("--first-seed", type=click.IntRange(0, limits.MAX_SEED - limits.MAX_SEEDS), default=0, show_default=True,
              help="First training seed; the seeds are consecutive.")
@click.option("--epochs", type=click.IntRange(1, limits.MAX_EPOCHS), default=300, show_default=True,
              help="At most this many epochs.")
@click.option("--patience", type=click.IntRange(0, limits.MAX_EPOCHS), default=20, show_default=True,
              help="Early-stopping patience (epochs).")
@click.option("--hidden", default="64,64", show_default=True, help="Hidden layer widths, comma-separated.")
@click.option("--batch-size", type=click.IntRange(1, limits.MAX_BATCH_SIZE), default=256, show_default=True,
              help="Steps per minibatch.")
@click.option("--lr", type=FiniteFloatRange(0, 1e3, min_open=True), default=1e-3, show_default=True,
              help="Adam learning rate.")
@click.option("--val-fraction", type=FiniteFloatRange(0, 1, max_open=True), default=0.2, show_default=True,
              help="Share of episodes held out for early stopping.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
              help="Torch device; auto = cuda when available.")
@click.option("--method", type=click.Choice(list(METHODS)), help="Method to train as [default: the dataset's].")
@click.option("--successful-only", is_flag=True,
              help="Leave out failed demonstrations (episodes recorded with success false).")
@click.option("--force", is_flag=True,
              help="Replace iteration k's policies even when later iterations were built on them (Σ_{k+1} "
                   "estimated from them, episodes of k + 1 collected); refused otherwise.")
def train(dataset, iteration, seeds, first_seed, epochs, patience, hidden, batch_size, lr, val_fraction, device,
          method, successful_only, force):
    """Train the action and mode policies on iterations 1..k.

    Action policy: manual steps only, clean action as the label (one network for all manual
    modes, one per manual mode for s-dipa-minus). Mode policy: a classifier over modes on
    every step. Without partial automation: one policy on every step. The seeds' checkpoints
    (safetensors + JSON) become iteration k's checkpoint set in
    <dataset>/dipa/policies/iter-<k>/ once all are written, replacing the previous set; a
    training that fails or is interrupted leaves the previous set as it was. Once Σ_{k+1}
    was estimated from the set or iteration k + 1 collected, replacing it needs --force.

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
    between = 4 * sum(a * b + b for a, b in zip(widths, widths[1:]))  # the input and output layers come on top
    if between > limits.MAX_NETWORK_BYTES:
        raise click.BadParameter(f"{hidden!r}: the weights between these layers take {between} bytes, more than "
                                 f"the {limits.MAX_NETWORK_BYTES} a checkpoint may hold", param_hint="--hidden")
    config = TrainIterationConfig(dataset=dataset, iteration=iteration, seeds=seeds, first_seed=first_seed,
                                  method=method, train=dict(epochs=epochs, patience=patience, hidden=widths,
                                                            batch_size=batch_size, lr=lr,
                                                            val_fraction=val_fraction, device=device),
                                  successful_only=successful_only, force=force)

    at_limit = []
    epochs_bar = EpochBar()

    def report(result):
        import json

        from dipa_cli.learning.system import LOSSES_FILE

        epochs_bar.close()
        losses = json.loads((result.out_dir / LOSSES_FILE).read_text())  # this training's own file, just written
        click.echo(f"seed {result.seed} [{result.seconds:.1f} s, {result.device}]:")
        for name, fit in result.networks.items():
            val = "-" if fit.best_val_loss is None else f"{fit.best_val_loss:.4g}"
            limit = fit.epochs_run == epochs and (fit.val_steps == 0 or fit.epochs_run - fit.best_epoch < patience)
            if limit:
                at_limit.append(f"seed {result.seed} {name}")
            click.echo(f"  {name} [{losses[name]['loss']}]: validation loss {val} at best epoch {fit.best_epoch}, "
                       f"final train loss {fit.final_train_loss:.4g}; "
                       + (f"ran all {epochs} epochs" if limit else f"early stopping ended it after {fit.epochs_run}"))

    with epochs_bar:
        results = train_iteration(config, progress=report, on_epoch=epochs_bar.epoch_done)
    click.echo(f"trained {len(results)} seed(s) on iterations 1..{iteration}: {results[0].out_dir.parent}")
    if at_limit:
        click.echo(f"warning: the --epochs {epochs} limit, not early stopping, ended training of "
                   f"{', '.join(at_limit)}; more epochs may fit better", err=True)


class EpochBar:
    """On a terminal, a bar per network over its epochs: the loss, the validation loss and the
    epochs since its best against the patience; nothing when stderr is not a terminal."""

    def __init__(self):
        self._bar = self._network = None

    def epoch_done(self, p) -> None:
        from dipa_cli.cli.progress import ProgressBar

        if self._bar is None or p.network != self._network:
            self.close()
            self._network = p.network
            self._bar = ProgressBar(total=p.epochs, desc=f"train {p.network}", unit="epoch", terminal_only=True)
        val = "" if p.val_loss is None else f", validation {p.val_loss:.4g}"
        patience = "" if p.val_loss is None or p.patience is None else f", patience {p.since_best}/{p.patience}"
        seeds = "" if p.networks == 1 else f", {p.training}/{p.networks} seeds training"
        self._bar.set_postfix_str(f"loss {p.train_loss:.4g}{val}{patience}{seeds}", refresh=False)
        self._bar.update(p.epoch - self._bar.n)  # redrawn at most every 0.1 s

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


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
@click.option("--decoding", type=click.Choice([*OR_DECODINGS, "constrained"]), default=DEFAULT_OR_DECODING,
              show_default=True,
              help="How o^R, the mode the mode policy predicts on a recorded step, is decoded: bound to the cycle "
                   "from the demonstrated previous mode, from its own previous prediction (errors persist, as "
                   "when it drives), or the free arg-max of φ(s_t); constrained is the old name of "
                   "demonstrated-previous.")
def update_disturbance(dataset, iteration, mask, full_covariance, held_out, folds, decoding):
    """Estimate Σ_{k+1} from iteration k's policy errors.

    Σ = mean over the masked steps of (â − a*)², where â is what the learned system does there
    and a* the operator's action: for dipa (predicted-manual, the paper's) on the steps the
    mode policy predicts manual, the operator's manual action in that mode — recorded where the
    operator was in it, else asked of the operator (a scripted one answers from the state; a
    step nobody can answer is left out and counted). The split into action-error and
    mode-error parts, the timing slips and Σ per action dimension are recorded with it, and
    printed per named action dimension in the task's units, with σ = √Σ.

    \b
    Example:
      dipa update-disturbance --dataset datasets/pick_place-dipa-n1 --iter 1
    """
    import numpy as np

    from dipa_cli.dataset import DipaDataset
    from dipa_cli.loop.steps import DisturbanceConfig, update_disturbance_iteration
    from dipa_cli.report.tables import format_table
    from dipa_cli.tasks.registry import task_from_config

    est = update_disturbance_iteration(DisturbanceConfig(dataset=dataset, iteration=iteration, mask=mask,
                                                         full_covariance=full_covariance, held_out=held_out,
                                                         folds=folds,
                                                         or_decoding="demonstrated-previous"
                                                         if decoding == "constrained" else decoding))
    ds = DipaDataset.open(dataset)
    units = task_from_config(ds.task_name, ds.task_config).action_units
    click.echo(f"Σ_{iteration + 1} ({est.mask} mask{', full covariance, its diagonal' if full_covariance else ''}): "
               f"{est.steps} steps, {est.mode_error_steps} with a wrong mode, {est.timing_slip_steps} of them "
               f"timing slips")
    wrong = est.wrong_modes
    if wrong:
        minus = est.provenance.get("dipa_minus", {})
        click.echo(f"o^R decoded {est.provenance['or_decoding']}: {wrong['wrong']} of {wrong['steps']} steps with a "
                   f"wrong mode ({wrong['timing_slips']} timing slips, {wrong['near_switch']} others next to a "
                   f"switch, {wrong['away_from_switch']} away from any switch)"
                   + (f"; DIPA(-)'s Σ on the same systems: trace {minus['trace']:.3g} (this Σ: "
                      f"{est.trace():.3g})"
                      if "trace" in minus else ""))
    columns = [np.asarray(v, np.float64) for v in (est.sigma, est.action_error_part, est.mode_error_part)]
    sigma, action_part, mode_part = (np.diag(v) if v.ndim == 2 else v for v in columns)
    squared = [f" {u}²" if u else "" for u in units]
    rows = [[name, f"{s:.3g}{sq}", f"{np.sqrt(s):.3g}{f' {u}' if u else ''}", f"{a:.3g}{sq}", f"{m:.3g}{sq}"]
            for name, u, sq, s, a, m in zip(ds.action_names, units, squared, sigma, action_part, mode_part)]
    click.echo(format_table(["action", "Σ (variance)", "σ", "action-error part of Σ", "mode-error part of Σ"],
                            rows))
    targets = est.targets
    click.echo(f"targets: {targets['recorded']} recorded, {targets['queried']} asked of the operator"
               + (f", {targets['fallback']} left out (the operator could not say)" if targets["fallback"] else ""))


@click.command(cls=TaskOptionsCommand)
@DATASET
@click.option("--iter", "iteration", type=ITERATION, help="Evaluate the iteration-k policies.  [required unless "
              "--lerobot-policy]")
@click.option("--lerobot-policy", type=click.Path(path_type=Path),
              help="Evaluate this policy trained by lerobot-train instead (its checkpoints/<step>/pretrained_model "
                   "folder), on the task without partial automation, as BC and DART.")
@click.option("--test-episodes", type=click.IntRange(1, limits.MAX_EPISODES), default=10, show_default=True,
              help="Test episodes per training seed.")
@task_options
@decoding_option()
@click.option("--seed", type=click.IntRange(0, limits.MAX_SEED), default=0, show_default=True,
              help="Root seed of the test episodes.")
@click.option("--workers", type=click.IntRange(1, limits.MAX_WORKERS), help="Worker processes [default: CPU count].")
@click.option("--name", help="Name of the stored evaluation, a plain folder name [default: from the options].")
@click.option("--stall-steps", type=click.IntRange(0, limits.MAX_EPISODE_FRAMES), default=10, show_default=True,
              help="End an episode as failed after this many steps without motion or mode change; 0: never.")
def evaluate(dataset, iteration, lerobot_policy, test_episodes, task_flags, extra_options, decoding, seed,
             workers, name, stall_steps):
    """Test the learned system alone on held-out seeds.

    The mode policy picks the mode (bound to the task's cycle unless --decoding free), the
    action policy acts in manual modes, the automatic policy in automatic ones; no operator, no
    disturbance. Metrics and rollouts are stored under the dataset. --objects/--threshold
    evaluate under another configuration than collected.

    A policy trained by lerobot-train on the dataset (ACT, Diffusion) is evaluated with
    --lerobot-policy on the same test episodes and stored beside the others, so that
    `dipa report` shows it next to BC and DART; the camera views among its inputs are
    rendered from the env at every step.

    \b
    Examples:
      dipa evaluate --dataset datasets/pick_place-dipa-n1 --iter 2 --test-episodes 10
      dipa evaluate --dataset datasets/pick_place-bc-n1 --lerobot-policy outputs/act/checkpoints/last/pretrained_model
    """
    from dipa_cli.cli.collect_cmd import ProgressLine
    from dipa_cli.rollout.evaluate import EvaluateConfig
    from dipa_cli.rollout.evaluate import evaluate as run_evaluate
    from dipa_cli.tasks.registry import task_from_config

    if (iteration is None) == (lerobot_policy is None):
        raise click.UsageError("give --iter K (dipa's policies) or --lerobot-policy PATH, one of them")
    if lerobot_policy is not None:  # its camera inputs are rendered offscreen
        from dipa_cli.cli.options import choose_offscreen_gl

        choose_offscreen_gl()
    config = EvaluateConfig(dataset=dataset, iteration=iteration or 1, episodes=test_episodes,
                            task_options=parse_task_options(task_flags, extra_options),
                            constrained=decoding == "constrained", seed=seed, workers=workers, name=name,
                            stall_steps=stall_steps, lerobot_policy=lerobot_policy)

    def total() -> int:  # read once the evaluation has loaded the set, so a refused one prints only its error
        from dipa_cli.learning.checkpoints import set_seeds

        return test_episodes * (1 if lerobot_policy else len(set_seeds(dataset, iteration)))

    with ProgressLine(total, "evaluate " + ("lerobot policy" if lerobot_policy else f"iter {iteration}")) as bar:
        m = run_evaluate(config, progress=bar.result_done)
    modes = {mode.id: mode.name for mode in task_from_config(m["task"], m["task_config"]).modes}

    def switches(counts: dict) -> str:
        named = []
        for pair, count in counts.items():
            a, b = (int(i) for i in pair.split("->"))
            named.append(f"{modes.get(a, a)} → {modes.get(b, b)} ×{count}")
        return f" ({', '.join(named)})" if named else ""

    click.echo(f"success {m['success_rate']:.0%} ± {m['success_rate_std']:.0%} over training seeds "
               f"{m['training_seeds']} ({m['episodes']} episodes); steps to success "
               f"{'-' if m['steps_to_success'] is None else round(m['steps_to_success'])}; "
               f"{m['mode_switches']:.1f} mode switches per episode")
    if m["judge"] is None:
        click.echo("switches not judged: the task names no operator to judge them")
    else:
        click.echo(f"a first wrong switch (one the {m['judge']} operator would not make): in "
                   f"{m['episodes_with_wrong_switch']} episodes{switches(m['first_wrong_switches'])}; in "
                   f"{m['failed_with_wrong_switch']} of the {m['failed_episodes']} failed episodes"
                   f"{switches(m['first_wrong_switches_in_failures'])}")
        succeeded = m["episodes_with_wrong_switch"] - m["failed_with_wrong_switch"]
        if succeeded:
            click.echo(f"  {succeeded} of the episodes with a wrong switch succeeded all the same: a switch the "
                       f"operator would not make at that step need not fail the episode")
    if m["stalled_episodes"]:
        click.echo(f"{m['stalled_episodes']} episodes ended early, standing still for {stall_steps} steps")
    click.echo(f"stored in {m['stored_in']}")
