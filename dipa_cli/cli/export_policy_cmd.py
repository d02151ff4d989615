"""``dipa export-policy``: a trained system as a LeRobot policy folder."""

from __future__ import annotations

from pathlib import Path

import click

from dipa_cli import limits
from dipa_cli.cli.options import ITERATION, decoding_option


@click.command("export-policy")
@click.option("--dataset", type=click.Path(path_type=Path), required=True, help="Dataset folder.")
@click.option("--iter", "iteration", type=ITERATION, required=True, help="The iteration whose trained set to export.")
@click.option("--seed", type=click.IntRange(0, limits.MAX_SEED), help="The training seed [default: the set's first].")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="The policy folder to write (new).")
@decoding_option()
def export_policy(dataset, iteration, seed, out, decoding):
    """Write a trained system as a LeRobot policy (type dipa).

    The folder holds the mode policy and the action policy (weights in safetensors) and the
    task whose automatic motions it runs; `lerobot-eval` and `lerobot-rollout` take it as
    --policy.path=OUT with the lerobot_policy_dipa plugin installed (docs/lerobot.md).

    \b
    Example:
      dipa export-policy --dataset datasets/reach-dipa --iter 2 --out outputs/dipa-reach
      lerobot-eval --policy.path=outputs/dipa-reach --env.type=dipa --env.dataset=datasets/reach-dipa
    """
    from dipa_cli.learning.lerobot_dipa.export import export_policy as export

    written = export(dataset, iteration, out, seed=seed, constrained=decoding == "constrained")
    click.echo(f"{written}: LeRobot policy (type dipa) of iteration {iteration} of {dataset}")
