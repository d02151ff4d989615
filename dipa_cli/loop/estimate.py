"""What ``dipa run`` would do, and how long it would take, without doing any of it.

    dipa run --task pick_place --methods dipa,bc --iterations 5 --runs 3 --objects 1 --dry-run

The expected time comes from the study's own step records (``<run>/dipa/timing.json``, the
seconds each run spent per kind of step) where it has any: the mean seconds of a step of that
kind in the same cell (method variant and task variant), else in the whole study. Without any,
it comes from ``DEFAULT_SECONDS_PER_FRAME``, scaled by the frames a step handles at most (its
episodes times the task's step limit).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from dipa_cli.dataset import paths
from dipa_cli.loop.run import (
    STEPS,
    RunConfig,
    RunSpec,
    check_settings_unchanged,
    computes,
    missing_steps,
    plan_groups,
    plan_runs,
    read_experiment,
    run_steps_done,
)

DEFAULT_SECONDS_PER_FRAME = {"collect": 7e-4, "train": 3e-3, "disturbance": 6e-5, "evaluate": 3e-4}
"""Seconds per frame of the step limit a step handles (collect and evaluate: its episodes'; train
and disturbance: those of iterations 1..k), measured with ``dipa demo`` (pick-and-place N = 1,
fast pace, 300 epochs at most) on a shared 2-core machine with 2 workers."""


@dataclass(frozen=True)
class CellEstimate:
    method: str
    task_options: dict
    runs: int
    steps: int
    """Steps of the cell's runs in all (every iteration's four)."""
    to_do: dict[str, int]
    """Steps still to do, per kind."""
    seconds: float
    """Expected worker seconds of the steps still to do."""
    source: str
    """Where the per-step seconds came from: "this study's records" or "defaults"."""


@dataclass(frozen=True)
class StudyEstimate:
    out: Path
    cells: list[CellEstimate]
    workers: int
    worker_seconds: float
    wall_seconds: float
    """Worker seconds spread over the workers (at most one per run group)."""

    @property
    def steps(self) -> int:
        return sum(c.steps for c in self.cells)

    @property
    def to_do(self) -> dict[str, int]:
        return {step: sum(c.to_do[step] for c in self.cells) for step in STEPS}


def estimate_study(configs: RunConfig | Sequence[RunConfig]) -> StudyEstimate:
    """The grid of ``configs`` (as ``run_experiment`` would run it), its steps and their expected
    time; reads the experiment folder, if there is one, and writes nothing."""
    configs = [configs] if isinstance(configs, RunConfig) else list(configs)
    out = Path(configs[0].out)
    plan = plan_runs(configs)
    check_settings_unchanged(read_experiment(out), plan)
    cells: dict[str, list[tuple[RunSpec, RunConfig]]] = {}
    for run, config in plan:
        cells.setdefault(_cell(run), []).append((run, config))
    measured = {key: _measured(out, members) for key, members in cells.items()}
    overall = _pooled(list(measured.values()))
    estimates = []
    for key, members in cells.items():
        own = {step: mean for step, mean in measured[key].items() if mean is not None}
        seconds, to_do, source = 0.0, {step: 0 for step in STEPS}, set()
        for run, config in members:
            limit = _step_limit(run)
            for k, step in missing_steps(run, config, out / run.name):
                to_do[step] += 1
                if not computes(run, step):
                    continue
                if step in own or overall.get(step) is not None:
                    seconds += own.get(step, overall.get(step))
                    source.add("this study's records")
                else:
                    seconds += DEFAULT_SECONDS_PER_FRAME[step] * _frames(config, step, k, limit)
                    source.add("defaults")
        run, config = members[0]
        estimates.append(CellEstimate(run.label, run.task_options, len(members), len(members) * config.iterations
                                      * len(STEPS), to_do, seconds, " and ".join(sorted(source)) or "-"))
    worker_seconds = sum(c.seconds for c in estimates)
    workers = max(1, min(len(plan), configs[0].workers or os.cpu_count() or 1))
    workers = min(workers, len(plan_groups(plan, configs[0].stack, workers)))
    return StudyEstimate(out, estimates, workers, worker_seconds, worker_seconds / workers)


def _cell(run: RunSpec) -> str:
    return f"{run.label} {sorted(run.task_options.items())}"


def _measured(out: Path, members: list[tuple[RunSpec, RunConfig]]) -> dict[str, float | None]:
    """Mean seconds of a step done, per kind of step, over the cell's runs' step records."""
    totals = {step: [0.0, 0] for step in STEPS}
    for run, config in members:
        path = out / run.name / "dipa" / "timing.json"
        timing = paths.read_json(path) if path.exists() else {}
        if not isinstance(timing, dict):
            continue
        done = [step for _, step in run_steps_done(out / run.name, run, config) if computes(run, step)]
        for step in STEPS:
            seconds = timing.get(step)
            if isinstance(seconds, (int, float)) and done.count(step):
                totals[step][0] += seconds
                totals[step][1] += done.count(step)
    return {step: (s / n if n else None) for step, (s, n) in totals.items()}


def _pooled(cells: list[dict]) -> dict[str, float | None]:
    """The mean over the cells that have one, per kind of step."""
    pooled = {}
    for step in STEPS:
        means = [cell[step] for cell in cells if cell.get(step) is not None]
        pooled[step] = sum(means) / len(means) if means else None
    return pooled


def _step_limit(run: RunSpec) -> int:
    from dipa_cli.tasks.registry import load_task

    return load_task(run.task, **run.task_options).max_steps


def _frames(config: RunConfig, step: str, k: int, limit: int) -> int:
    """The frames a step handles at most: its episodes times the task's step limit."""
    if step == "collect":
        return config.episodes * limit
    if step == "evaluate":
        return config.episodes_tested(k) * len(config.decodings) * limit
    return k * config.episodes * limit
