"""Modes for a LeRobot dataset recorded without them, labelled by rules over its features.

A rules file (TOML) declares the task as a task file does (``tasks.declared``: modes with the
automatic modes' motions, cycle, policy inputs; the state and action names are the source's) and,
per mode, ``when`` conditions that label a frame with that mode::

    min_run = 2                 # runs of fewer frames join the run before them
    cycle = ["move", "grasp", "carry"]
    [[modes]]
    name = "move"               # no conditions: every frame no other mode claims
    manual = true
    [[modes]]
    name = "grasp"
    manual = false
    delta = { "gripper" = -0.5 }
    [[modes.when]]
    rate = "gripper"            # the gripper closing: its change per second below -0.2
    max = -0.2
    [[modes]]
    name = "carry"
    manual = true
    [[modes.when]]
    name = "gripper"            # a value (a region: min and/or max)
    max = 0.5
    [[modes.when]]
    speed = ["x", "y", "z"]     # the norm of these values' change per second
    min = 0.1

A dataset that already has a ``mode`` column (``import-lerobot --mode`` reads one, but cannot
say how the automatic modes move) is labelled by it instead: every mode gives the ``column``
value that stands for it, and no ``when``::

    [[modes]]
    name = "move"
    manual = true
    column = 0
    [[modes]]
    name = "grasp"
    manual = false
    column = 1
    delta = { "gripper" = -0.5 }

A condition reads ``name`` (its value), ``rate`` (its change per second to the next frame) or
``speed`` (the norm of several rates) of a state dimension, or of an action dimension with
``of = "action"``, and holds when that is within ``min`` and ``max``. A frame gets the first mode,
in the table's order, whose conditions all hold, otherwise the one mode without conditions.

The labels are then checked against the cycle: an episode must begin in the cycle's first mode
and go from each mode only to the next. Episodes that break it are reported (episode, frame,
from, to) and left out; the others become a dipa dataset of the ``declared`` task, which the
loop trains on (``dipa train --method dipa``).

With a task given (``label-modes --task`` / ``--task-file``: a dipa task or a robot's task file)
the task declares the modes, their motions and the cycle, and the source must have its names and
fps; the rules then give only ``min_run`` and, per mode of the task, its ``name`` and ``when`` or
``column``. The result is a dataset of that task, which ``collect`` extends where the task has
an env. Camera features and ``robot_type`` are kept either way (``import_lerobot``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from dipa_cli.convert.import_lerobot import LeRobotSource, ModeLabel, check_fits_task, read_lerobot, write_imported
from dipa_cli.dataset.dataset import DatasetSpec, DipaDataset
from dipa_cli.errors import DatasetError

CONDITION_KEYS = {"name", "rate", "speed", "of", "min", "max"}


@dataclass
class CycleBreak:
    episode: int
    frame: int
    came_from: str | None
    """The mode before (None at the episode's first frame)."""
    went_to: str

    def __str__(self) -> str:
        if self.came_from is None:
            return f"episode {self.episode}, frame 0: begins in {self.went_to}, not in the cycle's first mode"
        return f"episode {self.episode}, frame {self.frame}: {self.came_from} → {self.went_to} breaks the cycle"


@dataclass
class Labelling:
    dataset: DipaDataset
    breaks: list[CycleBreak]
    """The first break of each episode left out."""
    frames_per_mode: dict[str, int]
    """Frames of the kept episodes labelled with each mode."""
    left_out: list[str]
    """The source's features not carried over."""


def _condition(source: LeRobotSource, fps: float, raw: Any, where: str):
    """A function of one episode's (state, action) giving the frames where ``raw`` holds."""
    if not isinstance(raw, dict) or set(raw) - CONDITION_KEYS:
        raise DatasetError(f"{where}: a condition is a table of {', '.join(sorted(CONDITION_KEYS))}, got {raw!r}")
    of = raw.get("of", "state")
    if of not in ("state", "action"):
        raise DatasetError(f"{where}: of must be state or action, got {of!r}")
    names = source.state_names if of == "state" else source.action_names
    reads = [k for k in ("name", "rate", "speed") if k in raw]
    if len(reads) != 1:
        raise DatasetError(f"{where}: a condition reads one of name, rate and speed")
    read = reads[0]
    wanted = raw[read] if read == "speed" else [raw[read]]
    if not (isinstance(wanted, list) and wanted and all(isinstance(n, str) and n in names for n in wanted)):
        raise DatasetError(f"{where}: {read} must name {'' if read != 'speed' else 'a list of '}{of} dimensions "
                           f"({', '.join(names)}), got {raw[read]!r}")
    columns = [names.index(n) for n in wanted]
    bounds = []
    for key, default in (("min", -math.inf), ("max", math.inf)):
        value = raw.get(key, default)
        if type(value) not in (int, float) or (key in raw and not math.isfinite(value)):
            raise DatasetError(f"{where}: {key} must be a finite number, got {value!r}")
        bounds.append(float(value))
    if "min" not in raw and "max" not in raw:
        raise DatasetError(f"{where}: a condition needs min and/or max")
    low, high = bounds

    def holds(state: np.ndarray, action: np.ndarray) -> np.ndarray:
        values = (state if of == "state" else action)[:, columns].astype(np.float64)
        if read != "name":
            change = np.zeros_like(values)
            if len(values) > 1:
                change[:-1] = np.diff(values, axis=0) * fps
                change[-1] = change[-2]
            values = change
        value = np.linalg.norm(values, axis=1) if read == "speed" else values[:, 0]
        return (low <= value) & (value <= high)

    return holds


def _runs_joined(labels: np.ndarray, min_run: int) -> np.ndarray:
    """``labels`` with every run shorter than ``min_run`` (after the first) given the label before it."""
    out = labels.copy()
    start = 0
    for t in range(1, len(out) + 1):
        if t == len(out) or out[t] != out[start]:
            if start > 0 and t - start < min_run:
                out[start:t] = out[start - 1]
            start = t
    return out


def label_modes(source: str | Path, rules: dict[str, Any], out: str | Path, *, rules_name: str,
                task=None) -> Labelling:
    """Label ``source``'s frames by ``rules`` (a parsed rules file, see the module docstring),
    check them against the cycle and write the episodes that keep it to the new dataset ``out``,
    of the task the rules declare or of ``task`` (a configured dipa task, whose modes the rules
    then only label)."""
    rules = dict(rules)
    min_run = rules.pop("min_run", 1)
    if type(min_run) is not int or min_run < 1:
        raise DatasetError(f"min_run must be a whole number ≥ 1, got {min_run!r}")
    raw_modes = rules.get("modes")
    if not isinstance(raw_modes, list) or not all(isinstance(m, dict) for m in raw_modes):
        raise DatasetError("the rules must declare the modes: [[modes]] tables with name and manual")
    column_values = _column_values(raw_modes)
    if task is None:
        read, task = _read_declared(source, out, rules, raw_modes, column_values, min_run, rules_name)
        mode_ids = list(range(len(raw_modes)))
    else:
        mode_ids = _task_mode_ids(task, rules, raw_modes)
        read = (read_lerobot(source, out, relabel=True) if column_values is None else
                read_lerobot(source, out, [ModeLabel(v, task.modes[i].name, task.modes[i].manual)
                                           for v, i in zip(column_values, mode_ids)],
                             mode_ids=dict(zip(column_values, mode_ids))))
        check_fits_task(read, task)
    fps = read.fps
    conditions, fallback = [], []
    for mode_id, raw in zip(mode_ids, raw_modes if column_values is None else ()):
        name = task.modes[mode_id].name
        when = raw.get("when")
        if when is None:
            fallback.append(mode_id)
            continue
        if not isinstance(when, list) or not when:
            raise DatasetError(f"mode {name}: when must be a list of conditions ([[modes.when]] tables)")
        conditions.append((mode_id, [_condition(read, fps, c, f"mode {name}") for c in when]))
    if column_values is None and len(fallback) != 1:
        raise DatasetError(f"exactly one mode must have no conditions (the frames no other mode claims), "
                           f"got {len(fallback)}")
    names = [m.name for m in task.modes]
    kept, modes, breaks = [], [], []
    counts = dict.fromkeys(names, 0)
    for e, (state, action) in enumerate(read.episodes):
        if column_values is None:
            labels = np.full(len(state), fallback[0], np.int64)
            claimed = np.zeros(len(state), bool)
            for mode_id, tests in conditions:
                holds = np.logical_and.reduce([test(state, action) for test in tests]) & ~claimed
                labels[holds], claimed = mode_id, claimed | holds
        else:
            labels = read.modes[e]
        labels = _runs_joined(labels, min_run)
        found = _first_break(task, labels)
        if found is not None:
            t = found
            breaks.append(CycleBreak(e, t, names[labels[t - 1]] if t else None, names[labels[t]]))
            continue
        kept.append(e)
        modes.append(labels)
        for mode_id, n in zip(*np.unique(labels, return_counts=True)):
            counts[names[mode_id]] += int(n)
    if not kept:
        raise DatasetError(f"every episode breaks the cycle; the first: {breaks[0]}")
    spec = replace(DatasetSpec.from_task(task), robot_type=read.robot_type or task.robot_type)
    ds = write_imported(read.kept(kept), out, spec, modes)
    return Labelling(dataset=ds, breaks=breaks, frames_per_mode=counts, left_out=read.left_out)


def _read_declared(source, out, rules: dict, raw_modes: list[dict], column_values: list[int] | None, min_run: int,
                   rules_name: str) -> tuple[LeRobotSource, Any]:
    """The source read for rules that declare the task, and that ``declared`` task."""
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import load_task

    read = (read_lerobot(source, out, relabel=True) if column_values is None else
            read_lerobot(source, out, [ModeLabel(v, str(m.get("name")), bool(m.get("manual")))
                                       for v, m in zip(column_values, raw_modes)]))
    fps = read.fps if isinstance(read.fps, int) and read.fps > 0 else None
    if fps is None:
        raise DatasetError(f"{read.root}: meta/info.json gives no fps; rates need one")
    declaration = {"fps": fps, "max_steps": max(len(s) for s, _ in read.episodes), **rules,
                   "modes": [{k: v for k, v in m.items() if k not in ("when", "column")} for m in raw_modes],
                   "state": {"robot": [n for n in read.state_names if n not in read.environment_state_names],
                             "environment": read.environment_state_names},
                   "action": {"names": read.action_names},
                   "source": {"dataset": str(read.root.resolve()), "rules": rules_name,
                              **({"when": [m.get("when") for m in raw_modes]} if column_values is None
                                 else {"column": column_values}), "min_run": min_run}}
    for key in ("state", "action", "fps", "source"):
        if key in rules:
            raise DatasetError(f"the rules may not declare {key}: it is the source dataset's")
    try:
        return read, load_task("declared", **declaration)
    except TaskConfigError as err:
        raise DatasetError(f"the rules: {err}") from None


def _task_mode_ids(task, rules: dict, raw_modes: list[dict]) -> list[int]:
    """For rules that label the modes of a given task: each rules mode's id in the task (the
    task declares everything else, so the rules give only ``min_run`` and, per mode, its
    ``name`` and ``when`` or ``column``)."""
    extra = sorted(set(rules) - {"modes"})
    if extra:
        raise DatasetError(f"with --task, the task declares {extra[0]}; the rules give only min_run and the modes' "
                           f"name and when or column")
    ids, names = [], {mode.name: mode.id for mode in task.modes}
    for raw in raw_modes:
        keys = sorted(set(raw) - {"name", "when", "column"})
        if keys:
            raise DatasetError(f"with --task, the task declares the modes; mode {raw.get('name')!r} of the rules may "
                               f"give only name and when or column, not {keys[0]}")
        if raw.get("name") not in names:
            raise DatasetError(f"task {task.name} has no mode {raw.get('name')!r}; its modes: {', '.join(names)}")
        ids.append(names[raw["name"]])
    if len(set(ids)) != len(ids):
        raise DatasetError("the rules name a mode twice")
    return ids


def _column_values(raw_modes: list[dict]) -> list[int] | None:
    """The ``mode`` column value of each mode when the rules label by that column, else None."""
    given = ["column" in m for m in raw_modes]
    if not any(given):
        return None
    if not all(given) or any("when" in m for m in raw_modes):
        raise DatasetError("label by the mode column or by conditions: with column, every mode gives one "
                           "and none has when")
    values = [m["column"] for m in raw_modes]
    if not all(type(v) is int for v in values) or len(set(values)) != len(values):
        raise DatasetError(f"each mode's column must be a different whole number, got {values}")
    return values


def _first_break(task, labels: np.ndarray) -> int | None:
    """The first frame whose label the cycle does not allow, or None."""
    if labels[0] != task.cycle[0]:
        return 0
    in_cycle = set(task.cycle)
    for t in np.flatnonzero(np.diff(labels)) + 1:
        before = int(labels[t - 1])
        if before not in in_cycle or int(labels[t]) != task.next_mode(before):
            return int(t)
    return None

