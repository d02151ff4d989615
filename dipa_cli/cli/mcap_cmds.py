"""``dipa export-mcap`` and ``dipa import-mcap``: datasets to and from MCAP recordings."""

from __future__ import annotations

from pathlib import Path

import click

from dipa_cli import limits
from dipa_cli.errors import DipaError

PATH = click.Path(path_type=Path)


def parse_episode_ids(spec: str | None) -> list[int] | None:
    """``"0,3,5-9"`` → [0, 3, 5, 6, 7, 8, 9]; None → None (all)."""
    if spec is None:
        return None
    episodes = []
    for item in spec.split(","):
        lo, sep, hi = item.strip().partition("-")
        try:
            first, last = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise click.BadParameter(f"{item!r} is not an episode index or range (e.g. 0,3,5-9)",
                                     param_hint="--episode-ids") from None
        if last < first:
            raise click.BadParameter(f"{item!r} is an empty range", param_hint="--episode-ids")
        if last >= limits.MAX_EPISODES:
            raise click.BadParameter(f"{item!r} goes beyond episode {limits.MAX_EPISODES - 1}, the most dipa exports",
                                     param_hint="--episode-ids")
        episodes += range(first, last + 1)
    return episodes


@click.command(name="export-mcap")
@click.option("--dataset", type=PATH, required=True, help="Dataset folder.")
@click.option("--out", type=PATH, required=True, help="MCAP file to write.")
@click.option("--episode-ids", help="Episode indices and ranges, e.g. 0,3,5-9 [default: all].")
def export_mcap_cmd(dataset: Path, out: Path, episode_ids: str | None):
    """Write a dataset's episodes to an MCAP file (Foxglove).

    Foxglove and the mcap tools read it. Channels /dipa/state, /dipa/action (clean),
    /dipa/disturbance, /dipa/mode, /dipa/iteration and /dipa/success carry JSON messages with
    JSON schemas, one per frame at the dataset's fps; metadata records hold the task
    configuration and the Σ history.

    \b
    Example:
      dipa export-mcap --dataset datasets/reach-dipa --out reach.mcap --episode-ids 0-4
    """
    from dipa_cli.convert.mcap_export import export_mcap

    count = export_mcap(dataset, out, parse_episode_ids(episode_ids))
    click.echo(f"{out}: {count} episodes of {dataset}")


@click.command(name="import-mcap")
@click.argument("recording", type=PATH)
@click.option("--dataset", type=PATH, required=True,
              help="Dataset folder; created when missing, from the mapping's task or a dipa export's metadata.")
@click.option("--iter", "iteration", type=int, required=True, help="DIPA iteration k the recording belongs to.")
@click.option("--map", "mapping", type=PATH,
              help="Mapping file (JSON: topics and fields of state, action, mode, ...; see docs/sharing.md) "
                   "[default: the layout of `dipa export-mcap`].")
def import_mcap_cmd(recording: Path, dataset: Path, iteration: int, mapping: Path | None):
    """Turn a teleoperation recording into dataset episodes.

    The recording may come from a real robot. The mapped state, commanded action and mode
    (a mode topic or a mode button) are resampled to the dataset's fps and appended as
    iteration k, all in one commit; a bad recording or mapping writes nothing.

    \b
    Examples:
      dipa import-mcap teleop.mcap --dataset datasets/soil-real --iter 1 --map ur5e.json
      dipa import-mcap reach.mcap --dataset datasets/reach-copy --iter 1
    """
    from dipa_cli.convert.mcap_import import import_mcap, load_mapping

    loaded = load_mapping(mapping) if mapping else None
    spec = _task_spec(loaded.task) if loaded and loaded.task else None
    indices = import_mcap(recording, dataset, iteration=iteration, mapping=loaded, spec=spec)
    click.echo(f"{dataset}: iteration {iteration}: added episodes {indices[0]}..{indices[-1]} from {recording}")


def _task_spec(task: dict):
    """The dataset layout of the mapping's ``task`` (name, config, method)."""
    from dipa_cli.dataset import DatasetSpec
    from dipa_cli.methods import get_method
    from dipa_cli.rollout.collect import resolve_task

    method = get_method(task.get("method", "dipa"))
    config = dict(task.get("config", {}))
    if config.pop("partial_automation", method.partial_automation) != method.partial_automation:
        raise DipaError(f"mapping: task config partial_automation contradicts method {method.name}")
    return DatasetSpec.from_task(resolve_task(task["name"], config, method), method=method.name)
