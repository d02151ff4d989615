"""``dipa collect``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

import click

from dipa_cli.cli.options import (
    TaskOptionsCommand,
    choose_offscreen_gl,
    default_dataset,
    method_option,
    parse_device_options,
    parse_key_values,
    parse_size,
    parse_task_options,
    task_options,
)


@click.command(cls=TaskOptionsCommand, context_settings={"ignore_unknown_options": True, "allow_extra_args": True})
@click.option("--task", help="Task name, e.g. pick_place or reach (see `dipa tasks`).")
@click.option("--task-file", type=click.Path(path_type=Path),
              help="A TOML file naming the task (task = \"lerobot_robot\") and its options (docs/robots.md).")
@click.option("--iter", "iteration", type=int, required=True, help="DIPA iteration k to collect (uses Σ_k).")
@click.option("--episodes", type=int, default=10, show_default=True, help="Episodes to collect and add.")
@click.option("--operator", default="scripted", show_default=True, help="Operator backend (see `dipa operators`).")
@click.option("--operator-option", "operator_options", multiple=True, metavar="KEY=VALUE",
              help="An option of the operator (repeatable), e.g. operator_id=alice, keys=FILE (a key map) or "
                   "events=FILE (scripted presses) for human.")
@method_option()
@task_options
@click.option("--dataset", type=click.Path(path_type=Path),
              help="Dataset folder [default: datasets/<task>-<method>[-n<N>][-<threshold>]].")
@click.option("--seed", type=int, default=0, show_default=True, help="Root seed; same seed, same dataset.")
@click.option("--commit-every", type=float, default=2.0, show_default=True,
              help="Seconds between commits of finished episodes (human operators commit each one).")
@click.option("--tlx", is_flag=True,
              help="Once the collection has ended (not when interrupted), ask the person the six NASA-TLX workload "
                   "scales (0-100 in steps of 5) and store them in meta/dipa.json; --operator human only.")
@click.option("--takeover-margin", type=float, default=None,
              help="Takeover methods: the largest difference per action dimension, in the action's units, "
                   "between the learned and the operator's manual action let pass [default: 0.25].")
@click.option("--handback-steps", type=int, default=None,
              help="Takeover methods: consecutive agreeing steps after which the operator hands back "
                   "[default: 5].")
@click.option("--camera", "cameras", multiple=True, metavar="NAME[,NAME]",
              help="Record these views of the task as LeRobot video features observation.images.NAME "
                   "(see `dipa tasks`); repeatable.")
@click.option("--camera-size", default="128x128", show_default=True, metavar="WxH",
              help="Width and height of the camera frames (even, 32x32 to 640x480).")
@click.option("--camera-codec", type=click.Choice(["libsvtav1", "h264", "hevc"]), default=None,
              help="Encoder of the camera streams, as LeRobot's --dataset.vcodec: libsvtav1 (AV1, LeRobot's "
                   "default) keeps the renders closest; h264 costs less than half its CPU time. "
                   "[default: the dataset's; libsvtav1 for a new one]")
@click.pass_context
def collect(ctx, task, task_file, iteration, episodes, operator, operator_options, method, task_flags,
            extra_options, dataset, seed, commit_every, tlx, takeover_margin, handback_steps, cameras, camera_size,
            camera_codec):
    """Record demonstrations for iteration k.

    ε ~ N(0, Σ_k) is added to the operator's action on manual steps only (every step without
    partial automation; never for bc/bcpa); the clean action and ε are stored separately and
    every frame is tagged with the iteration. The dataset is created on first use.

    For a takeover method (hg-dipa, hg-dipa-disturbed) iterations 2.. are driven by the
    learned system of iteration k - 1, and the operator takes over where its mode or manual
    action departs from the operator's; every frame records who acted (intervention).

    \b
    A LeRobot teleoperator's and a second input device's configuration follow LeRobot's own
    syntax, --teleop.KEY=VALUE and --events.KEY=VALUE.

    \b
    Examples:
      dipa collect --task pick_place --iter 1 --episodes 10 --objects 2
      dipa collect --task reach --iter 1 --episodes 5 --operator human --operator-option operator_id=alice
      dipa collect --task reach --iter 1 --episodes 5 --operator human --operator-option keys=keys.json --tlx
      dipa collect --task reach --iter 2 --episodes 5 --method hg-dipa --takeover-margin 0.5
      dipa collect --task pick_place --iter 1 --episodes 10 --camera overview --camera-size 128x128
      dipa collect --task pick_place --iter 1 --episodes 10 --camera overview --camera-codec h264
      dipa collect --task-file my_arm.toml --iter 1 --episodes 10 --operator lerobot-teleop \\
          --teleop.type=so101_leader --teleop.port=/dev/ttyACM1 --events.type=keyboard \\
          --operator-option switch=n --operator-option stop=q
    """
    from dipa_cli.errors import DipaError
    from dipa_cli.methods import get_method
    from dipa_cli.operators.registry import operator_class
    from dipa_cli.rollout.collect import CollectConfig, resolve_task
    from dipa_cli.rollout.collect import collect as run_collect
    from dipa_cli.rollout.task_file import read_task_file

    if (task is None) == (task_file is None):
        raise click.UsageError("give one of --task and --task-file")
    if cameras:
        choose_offscreen_gl()
    devices = parse_device_options(ctx.args, ("teleop", "events"))
    if tlx and operator != "human":
        raise DipaError(f"--tlx asks the person who demonstrated for their workload; it needs --operator human, "
                        f"not {operator}")
    options = parse_task_options(task_flags, extra_options)
    if task_file is not None:
        task, from_file = read_task_file(task_file)
        options = from_file | options
    config = CollectConfig(task=task, iteration=iteration,
                           dataset=dataset or default_dataset(task_file.stem if task_file else task, method, options),
                           episodes=episodes, operator=operator,
                           operator_options=parse_key_values(operator_options, "--operator-option") | devices,
                           method=method, task_options=options, seed=seed, commit_every_s=commit_every,
                           takeover_margin=takeover_margin, handback_steps=handback_steps,
                           cameras=tuple(name for names in cameras for name in names.split(",")),
                           camera_size=parse_size(camera_size, "--camera-size"), camera_codec=camera_codec)
    with ProgressLine(episodes, f"collect iter {iteration}") as bar:
        progress = bar.episode_done
        if operator_class(operator).commits_each_episode:  # a person's time: each episode's burden
            manual_modes = resolve_task(task, options, get_method(method)).manual_modes

            def progress(ep, committed):
                """The person's burden in each episode, as the paper counts it."""
                bar.episode_done(ep, committed)
                bar.note(f"episode {bar.finished}/{episodes}: {'success' if ep.success else 'failed'}, "
                         f"{len(ep)} steps, {ep.manual_steps(manual_modes)} manual, {ep.mode_switches} switches, "
                         f"{ep.duration_s:.1f} s")

        summary = run_collect(config, progress=progress)
    from dipa_cli.report.tables import count

    click.echo(f"{summary.dataset}: iteration {summary.iteration}: {count(summary.episodes, 'episode')}, "
               f"{summary.frames} frames, success {summary.successes}/{summary.episodes}, "
               f"{summary.manual_steps} manual steps, "
               + (f"{summary.takeover_steps} takeover steps, " if summary.takeover_steps is not None else "")
               + f"Σ_{summary.iteration} ({sigma_in_words(summary)}), {summary.steps_per_s:.0f} steps/s")
    if tlx and summary.episodes:
        record_tlx(summary, ask_tlx(summary.episodes))


def sigma_in_words(summary) -> str:
    """The Σ a collection drew ε from, the variance per named action dimension in its units."""
    import numpy as np

    from dipa_cli.dataset import DipaDataset
    from dipa_cli.tasks.registry import task_from_config

    ds = DipaDataset.open(summary.dataset)
    units = task_from_config(ds.task_name, ds.task_config).action_units
    sigma = np.asarray(summary.sigma, np.float64)
    full = sigma.ndim == 2
    variances = ", ".join(f"{name} {v:.3g}{f' {u}²' if u else ''}"
                          for name, u, v in zip(ds.action_names, units, np.diag(sigma) if full else sigma))
    return f"{'full covariance, its diagonal' if full else 'variance per action dimension'}: {variances}"


class TlxRating(click.ParamType):
    """A NASA-TLX rating: 0 to 100 in steps of 5 (a bad answer is asked again)."""

    name = "rating"

    def __init__(self, scale: str):
        self.scale = scale

    def convert(self, value, param, ctx):
        from dipa_cli.errors import DipaError
        from dipa_cli.operators.tlx import check_rating

        try:
            return check_rating(self.scale, value)
        except DipaError as err:
            self.fail(str(err), param, ctx)


def ask_tlx(episodes: int) -> dict[str, int]:
    """The six NASA-TLX ratings, asked on the terminal (stderr; answers from stdin)."""
    from dipa_cli.errors import DipaError
    from dipa_cli.operators.tlx import SCALES

    click.echo(f"NASA-TLX for the {episodes} episode(s) just recorded: each scale 0 to 100 in steps of 5.", err=True)
    ratings = {}
    for scale, (title, question, low, high) in SCALES.items():
        try:
            ratings[scale] = click.prompt(f"{title}: {question} (0 = {low}, 100 = {high})", type=TlxRating(scale),
                                          err=True)
        except click.Abort:  # Ctrl-C or the end of the input
            click.echo(err=True)  # the error on a line of its own, not after the question
            raise DipaError(f"NASA-TLX not recorded: no answer for {title}; the {episodes} episode(s) are "
                            f"kept") from None
    return ratings


def record_tlx(summary, ratings: dict[str, int]) -> None:
    """Store the ratings in the dataset the collection wrote to, and say so."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.operators.tlx import workload_entry

    entry = workload_entry(summary.operator, summary.iteration, summary.episodes, ratings)
    with DipaDataset.open(summary.dataset, write=True) as ds:
        ds.record_workload([entry])
    click.echo(f"{summary.dataset}: NASA-TLX of {summary.operator['id']} for iteration {summary.iteration}: "
               f"raw TLX {entry['raw_tlx']:.1f} (" + ", ".join(f"{k} {v}" for k, v in entry["ratings"].items()) + ")")


class ProgressLine:
    """A progress bar on stderr with episodes, steps/s and the success rate so far. It appears
    with the first finished episode, so a refused command prints only its error; ``total`` may
    be a function, asked then."""

    def __init__(self, total: int | Callable[[], int], label: str):
        self.total, self.label = total, label
        self.steps = self.successes = 0
        self._bar = None

    def __enter__(self):
        import time

        self._start = time.perf_counter()
        return self

    def _tick(self, steps: int, success: bool, committed: int | None = None) -> None:
        import time

        from dipa_cli.cli.progress import ProgressBar, rate_is_meaningful

        if self._bar is None:
            total = self.total() if callable(self.total) else self.total
            self._bar = ProgressBar(total=total, desc=self.label, unit="ep", started=self._start)
        self.steps += steps
        self.successes += bool(success)
        self._bar.update(1)
        seconds = time.perf_counter() - self._start
        rate = f"{self.steps / seconds:.0f} steps/s, " if rate_is_meaningful(self._bar.n, seconds) else ""
        saved = "" if committed is None else f", {committed} committed"
        self._bar.set_postfix_str(f"{rate}success {self.successes}/{self._bar.n}{saved}")

    def episode_done(self, ep, committed: int) -> None:
        """A collected episode finished; ``committed`` of them are safely in the dataset."""
        self._tick(len(ep), ep.success, committed)

    @property
    def finished(self) -> int:
        return 0 if self._bar is None else self._bar.n

    def note(self, line: str) -> None:
        """A line on stderr above the bar."""
        self._bar.write(line, file=sys.stderr)

    def result_done(self, result: dict) -> None:
        """An evaluation episode (a ``metrics['per_episode']`` row) finished."""
        self._tick(result["steps"], result["success"])

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.close()
