"""``dipa view``."""

from __future__ import annotations

from pathlib import Path

import click

PATH = click.Path(path_type=Path)


@click.command()
@click.option("--dataset", "root", type=PATH, required=True, help="Dataset folder.")
@click.option("--episode", type=click.IntRange(min=0), required=True, help="Episode index to show.")
@click.option("--save", "out", type=PATH, required=True, help="Rerun recording (.rrd) to write.")
def view(root: Path, episode: int, out: Path):
    """Save one episode as a Rerun recording (.rrd).

    The recording holds the state, the clean action, the
    disturbance, the mode (with a log of mode changes) and the iteration per frame, on the
    frame_index and timestamp timelines: what lerobot-dataset-viz, which shows only action
    and state, leaves out; and, beside them, the frames of each camera the dataset records,
    decoded as LeRobot decodes them. Open it with `rerun FILE.rrd`. Needs
    `pip install 'dipa[view]'`.

    \b
    Example:
      dipa view --dataset datasets/reach-dipa --episode 3 --save reach-3.rrd && rerun reach-3.rrd
    """
    from dipa_cli.report.recording import save_episode_recording

    save_episode_recording(root, episode, out)
    click.echo(f"{out}: episode {episode} of {root}")
