"""``dipa dataset ...``: look at, check and convert datasets."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import click

from dipa_cli.cli.options import IndexList, ModeLabelType, TaskOptionsCommand, task_options

DIR = click.Path(path_type=Path)


@click.group()
def dataset():
    """Inspect, check, verify and merge dipa datasets.

    \b
    Example:
      dipa dataset info --dataset datasets/sample
    """


@dataset.command(name="info")
@click.option("--dataset", "root", type=DIR, required=True, help="Dataset folder.")
def info_cmd(root: Path):
    """Episodes, frames, operators and Σ history per iteration.

    Also the manual steps and mode switches per iteration.

    \b
    Example:
      dipa dataset info --dataset datasets/sample
    """
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.report.tables import dataset_summary

    click.echo(dataset_summary(DipaDataset.open(root)))


@dataset.command(name="validate")
@click.option("--dataset", "root", type=DIR, required=True, help="Dataset folder.")
@click.option("--all", "show_all", is_flag=True, help="List every problem, not only the first.")
def validate_cmd(root: Path, show_all: bool):
    """Check schema, columns, dtypes, modes and indices.

    Checks the schema, parquet columns and dtypes, modes and index continuity. Exits 0 when
    the dataset is valid, 2 otherwise.

    \b
    Example:
      dipa dataset validate --dataset datasets/sample --all
    """
    from dipa_cli.dataset.validate import validate
    from dipa_cli.errors import DatasetError

    problems = validate(root)
    if not problems:
        click.echo(f"{root}: valid")
        return
    if show_all:
        for p in problems[1:]:
            click.echo(f"  {p}", err=True)
    more = f" (and {len(problems) - 1} more; --all lists them)" if len(problems) > 1 and not show_all else ""
    raise DatasetError(f"{root} is not valid: {problems[0]}{more}")


def _import_task(task: str | None, task_file: Path | None, task_flags: dict, extra_options: tuple):
    """The task ``--task``/``--task-file`` and the task options name, or None."""
    from dipa_cli.cli.options import parse_task_options
    from dipa_cli.convert.import_lerobot import load_import_task
    from dipa_cli.rollout.task_file import read_task_file

    options = parse_task_options(task_flags, extra_options)
    if task is not None and task_file is not None:
        raise click.UsageError("give one of --task and --task-file")
    if task is None and task_file is None:
        if options:
            raise click.UsageError("task options configure the task of --task or --task-file; give one")
        return None
    if task_file is not None:
        task, from_file = read_task_file(task_file)
        options = from_file | options
    return load_import_task(task, options)


def _task_words(task: str | None, task_file: Path | None, task_flags: dict, extra_options: tuple) -> str | None:
    """``--task``/``--task-file`` and the task options as a command line repeats them, or None."""
    from dipa_cli.cli.options import parse_task_options

    if task is None and task_file is None:
        return None
    named = ["--task-file", str(task_file)] if task_file is not None else ["--task", task]
    for key, value in parse_task_options(task_flags, extra_options).items():
        named += ["--option", f"{key}={value if isinstance(value, str) else json.dumps(value)}"]
    return shlex.join(named)


TASK = click.option("--task", help="The dipa task the data belongs to, e.g. reach (see `dipa tasks`); its "
                                   "options as for collect.")
TASK_FILE = click.option("--task-file", type=click.Path(path_type=Path),
                         help="A task file (TOML, e.g. a robot's, docs/robots.md) the data belongs to.")


@dataset.command(name="import-lerobot", cls=TaskOptionsCommand)
@click.argument("source", type=DIR)
@click.option("--out", type=DIR, required=True, help="New dipa dataset folder (must not exist).")
@TASK
@TASK_FILE
@task_options
@click.option("--mode", "mode_table", type=ModeLabelType(), multiple=True,
              help="One mode of the table SOURCE's mode column is read with (repeatable, in mode order), "
                   "e.g. 0=reach:manual; with --task, NAME is one of the task's modes.")
@click.option("--mode-name", help="Without a task or a mode column: the name of the one mode every step gets "
                                  "[default: manual].")
@click.option("--task-name", help="Without --task: the name recorded for the data's task [default: imported].")
def import_lerobot_cmd(source: Path, out: Path, task: str | None, task_file: Path | None, task_flags: dict,
                       extra_options: tuple, mode_table: tuple, mode_name: str | None, task_name: str | None):
    """Copy a plain LeRobot v3.0 dataset into a new dipa one.

    With --task (or --task-file) the data belongs to that dipa task: SOURCE must have its
    state and action names and fps, and its mode column holds the task's mode ids (or values
    --mode maps to the task's modes by name). The dataset then runs DIPA's loop: train (the
    first `dipa train --method` records the method), update-disturbance, evaluate and, for a
    task dipa can drive, collect. Without a mode column, a task of several modes is labelled
    with `dipa dataset label-modes --task`.

    Without a task, a mode column is read with the mode table given by --mode (the k-th
    --mode becomes mode k, the cycle follows their order), or every step gets one manual
    mode; such a dataset records no task and cannot be trained.

    Camera features (observation.images.<camera>, video) and robot_type are kept; the video
    files are copied, or encoded again when dipa does not write their codec. Each episode is
    iteration 1 with zero disturbance. SOURCE is not modified.

    \b
    Examples:
      dipa dataset import-lerobot ~/lerobot/reach --out datasets/reach --task reach
      dipa dataset import-lerobot ~/lerobot/my_arm --out datasets/my_arm --task-file my_arm.toml \\
          --mode 0=reach:manual --mode 1=press:auto
      dipa train --dataset datasets/reach --iter 1 --method dipa
    """
    from dipa_cli.convert.import_lerobot import ModeLabel, import_lerobot
    from dipa_cli.errors import DatasetError

    if mode_table and mode_name is not None:
        raise DatasetError("--mode-name names the one mode of data without a mode column; with --mode, the "
                           "names come from --mode")
    the_task = _import_task(task, task_file, task_flags, extra_options)
    if the_task is not None and (mode_name is not None or task_name is not None):
        raise DatasetError(f"--{'mode-name' if mode_name is not None else 'task-name'} is for data without a task; "
                           f"with --task, the task names its modes")
    result = import_lerobot(source, out, task=the_task, mode_name="manual" if mode_name is None else mode_name,
                            task_option=_task_words(task, task_file, task_flags, extra_options),
                            task_name=task_name, mode_table=[ModeLabel(*row) for row in mode_table])
    ds = result.dataset
    _report_left_out(result.left_out)
    click.echo(f"{out}: imported {ds.num_episodes} episodes, {ds.num_frames} frames from {source}"
               + (f" for task {ds.task_name}" if the_task is not None else "") + _cameras_of(ds))


def _cameras_of(ds) -> str:
    return f", cameras {', '.join(ds.video_keys)}" if ds.video_keys else ""


def _report_left_out(left_out: list[str]) -> None:
    if left_out:
        click.echo(f"not carried over: {', '.join(left_out)} (dipa keeps the state, the action, the mode and "
                   f"the cameras)", err=True)


@dataset.command(name="label-modes", cls=TaskOptionsCommand)
@click.argument("source", type=DIR)
@click.option("--rules", type=click.Path(path_type=Path), required=True,
              help="TOML file: the modes, their motions and cycle, and the conditions that label each mode.")
@click.option("--out", type=DIR, required=True, help="New dipa dataset folder (must not exist).")
@TASK
@TASK_FILE
@task_options
def label_modes_cmd(source: Path, rules: Path, out: Path, task: str | None, task_file: Path | None,
                    task_flags: dict, extra_options: tuple):
    """Label the modes of a plain LeRobot dataset by rules.

    Each frame gets the first mode whose conditions hold (a value's region, its rate of
    change such as a gripper closing, a speed threshold), else the mode without conditions;
    or, where every mode names its `column` value, the mode SOURCE's mode column gives.
    Episodes whose labels break the mode cycle are listed (episode, frame) and left out; the
    rest become a dipa dataset, iteration 1, of the task the rules declare, or with --task /
    --task-file of that task (the rules then give only each mode's name and conditions).
    Camera features and robot_type are kept. The rules file's format is in docs/robots.md.
    SOURCE is not modified.

    \b
    Examples:
      dipa dataset label-modes ~/lerobot/my_arm --rules modes.toml --out datasets/my_arm-modes
      dipa dataset label-modes ~/lerobot/reach --rules reach-modes.toml --task reach --out datasets/reach
      dipa train --dataset datasets/my_arm-modes --iter 1 --method dipa
    """
    from dipa_cli.convert.labelling import label_modes
    from dipa_cli.dataset.paths import read_toml

    the_task = _import_task(task, task_file, task_flags, extra_options)
    result = label_modes(source, read_toml(rules, "rules file"), out, rules_name=str(rules), task=the_task)
    for cycle_break in result.breaks:
        click.echo(f"left out: {cycle_break}", err=True)
    ds = result.dataset
    _report_left_out(result.left_out)
    per_mode = ", ".join(f"{name} {n}" for name, n in result.frames_per_mode.items())
    click.echo(f"{out}: {ds.num_episodes} episodes, {ds.num_frames} frames labelled ({per_mode}); "
               f"{len(result.breaks)} episodes broke the cycle and were left out{_cameras_of(ds)}")


@dataset.command(name="compact")
@click.option("--dataset", "root", type=DIR, required=True, help="Dataset folder.")
def compact_cmd(root: Path):
    """Merge a dataset's files into one of each kind.

    The data files and the episode files each become one file, atomically; a dataset that
    `dipa dataset validate` rejects is refused.

    \b
    Example:
      dipa dataset compact --dataset datasets/sample
    """
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.dataset.validate import check_valid

    check_valid(root)  # compacting rewrites every file: not from files validate rejects
    with DipaDataset.open(root, write=True) as ds:
        before = ds.compact_all()
    click.echo(f"{root}: merged {before} data files into 1")


@dataset.command(name="drop-episodes")
@click.option("--dataset", "root", type=DIR, required=True, help="Dataset folder.")
@click.option("--episode-ids", "episode_ids", type=IndexList(), required=True,
              help="Episodes to remove: numbers and ranges, e.g. 3,5-7.")
def drop_episodes_cmd(root: Path, episode_ids: list[int]):
    """Remove episodes (e.g. botched demonstrations) atomically.

    The remaining episodes keep their data and order and are renumbered 0..N-1, as LeRobot
    expects; metadata, statistics and the manifest follow. Ids that do not exist are refused
    and nothing is changed. Checkpoints trained on the old numbering are not touched.

    \b
    Example:
      dipa dataset drop-episodes --dataset datasets/reach-dipa --episode-ids 3,5-7
    """
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.dataset.validate import check_valid

    check_valid(root)  # every file is rewritten: not from files validate rejects
    with DipaDataset.open(root, write=True) as ds:
        before = ds.num_episodes
        ds.drop_episodes(episode_ids)
        click.echo(f"{root}: dropped {before - ds.num_episodes} episodes; {ds.num_episodes} episodes, "
                   f"{ds.num_frames} frames remain")


@dataset.command(name="verify")
@click.option("--dataset", "root", type=DIR, required=True, help="Dataset folder.")
def verify_cmd(root: Path):
    """Check every file against the content manifest.

    The manifest lists sha256 and size per file; check a copy, e.g. after copying the folder
    to another machine. Prints one line per missing, truncated, altered or unlisted file and
    exits 2 if there is any. Files under dipa/ that the manifest does not cover (evaluations,
    reports) are listed as notes and do not fail the check.

    \b
    Example:
      rsync -a robot-pc:datasets/pick_place-dipa-n1 datasets/
      dipa dataset verify --dataset datasets/pick_place-dipa-n1
    """
    from dipa_cli.dataset.verify import verify
    from dipa_cli.errors import DatasetError

    report = verify(root)
    for line in report.problems + report.notes:
        click.echo(line)
    if report.problems:
        count = len(report.problems)
        raise DatasetError(f"{root} does not match its manifest ({report.checked} files listed): "
                           f"{count} problem{'s' if count > 1 else ''} (after a deliberate edit, e.g. by "
                           f"lerobot-edit-dataset, `dipa dataset adopt --dataset {root}` reseals it once it validates)")
    click.echo(f"{root}: {report.checked} files match the manifest")


@dataset.command(name="merge")
@click.argument("a", type=DIR)
@click.argument("b", type=DIR)
@click.option("--out", type=DIR, required=True, help="New dataset folder (must not exist).")
def merge_cmd(a: Path, b: Path, out: Path):
    """Merge two datasets' episodes into a new dataset.

    Both must have the same task configuration. A's episodes come first, then B's,
    renumbered; each keeps its provenance (operator, host, time, seed) and notes where it
    came from. The Σ histories must agree on every iteration both have. Refused merges write
    nothing. Checkpoints and evaluations are not copied.

    \b
    Example:
      dipa dataset merge robot-a/reach-dipa robot-b/reach-dipa --out datasets/reach-dipa
    """
    from dipa_cli.convert.merge import merge_datasets

    merged = merge_datasets(a, b, out)
    click.echo(f"{out}: {merged.num_episodes} episodes, {merged.num_frames} frames, "
               f"iterations {merged.iterations}, Σ history 1..{len(merged.sigma_history)}")


@dataset.command(name="adopt")
@click.option("--dataset", "root", type=DIR, required=True, help="The folder an edit by LeRobot's tools left.")
@click.option("--from", "sources", type=DIR, multiple=True,
              help="A dipa dataset the folder was made from (repeatable); rebuilds meta/dipa.json from them.")
def adopt_cmd(root: Path, sources: tuple[Path, ...]):
    """Make a folder edited by LeRobot's tools a dataset again.

    For the output of lerobot-edit-dataset (merge, delete_episodes, split, remove_feature,
    recompute_stats), changed in place. With --from, meta/dipa.json is rebuilt: task,
    modes, names and the Σ history from the sources (which must agree), each episode's
    provenance from the source episode with the same steps. Without --from, the folder's own
    meta/dipa.json is kept (recompute_stats keeps it). Only when the folder then validates are the
    sidecar and the manifest written; otherwise nothing changes. Episodes found in no source
    keep their steps but not who recorded them, their seed or success; a removed dipa column
    cannot be restored.

    \b
    Examples:
      lerobot-edit-dataset --repo_id local/pp --root datasets/pp --new_root datasets/pp-short \\
          --operation.type delete_episodes --operation.episode_indices "[3]"
      dipa dataset adopt --dataset datasets/pp-short --from datasets/pp
      dipa dataset adopt --dataset datasets/pp-restats
    """
    from dipa_cli.convert.adopt import adopt

    report = adopt(root, sources)
    how = f"meta/dipa.json rebuilt from {len(sources)} source{'s' if len(sources) > 1 else ''}" if report.rebuilt \
        else "its meta/dipa.json kept"
    click.echo(f"{root}: adopted {report.episodes} episodes, {how}; valid, manifest resealed")
    if report.unmatched:
        click.echo(f"{root}: {len(report.unmatched)} episodes found in no source ({_first_ids(report.unmatched)}): "
                   f"operator, seed, success and duration unknown (recorded as imported, seed null, not successful)",
                   err=True)


def _first_ids(ids: list[int]) -> str:
    shown = ", ".join(map(str, ids[:10]))
    return shown + (f" and {len(ids) - 10} more" if len(ids) > 10 else "")


@dataset.command(name="upgrade")
@click.option("--dataset", "root", type=DIR, help="Dataset folder, rewritten in place.")
@click.option("--experiment", type=DIR, help="An experiment folder (`dipa run --out`): every dataset in it.")
def upgrade_cmd(root: Path | None, experiment: Path | None):
    """Rewrite an older dipa format as the current one.

    Format 2 keeps the robot's own state in observation.state and the scene's (object
    positions, soil heights, the task's progress) in observation.environment_state, both
    named, as LeRobot's policies expect; format 1 had the whole state in observation.state.
    Task options added since the dataset was recorded are written into its configuration
    with the value it was recorded with. One atomic commit per dataset: the manifest is
    resealed and the dataset validates afterwards. Checkpoints and evaluations stay as they are.

    \b
    Examples:
      dipa dataset upgrade --dataset datasets/pick_place-dipa-n2
      dipa dataset upgrade --experiment datasets/pick_place-study
    """
    from dipa_cli.convert.upgrade import datasets_in, upgrade
    from dipa_cli.dataset.sidecar import FORMAT_VERSION

    if (root is None) == (experiment is None):
        raise click.UsageError("give one of --dataset and --experiment")
    for path in [root] if root is not None else datasets_in(experiment):
        report = upgrade(path)
        if report.from_version == FORMAT_VERSION:
            click.echo(f"{path}: already format {FORMAT_VERSION}; nothing to do")
            continue
        filled = "".join(f"; {k} = {v} (as recorded before the option existed)"
                         for k, v in report.filled_options.items())
        environment = ", ".join(report.environment_state_names) or "none"
        click.echo(f"{path}: format {report.from_version} -> {FORMAT_VERSION}, {report.files} files rewritten; "
                   f"environment state: {environment}{filled}")
