"""``run_experiment``: Alg. 1 for every (method, task variant, seed), resumable and parallel.

    dipa run --task pick_place --methods dipa,bc --iterations 5 --episodes 10 --runs 3 --objects 1 --objects 2

Each run is one normal dipa dataset under the experiment folder, so the single commands can
inspect or continue it. The runs and their steps are planned in ``loop.plan``; this module runs
them on local processes, or hands them to the Ray executor (``loop.cluster``).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Callable, Sequence

from dipa_cli.artifacts import EXPERIMENT_TIMING
from dipa_cli.dataset import paths
from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.loop.cluster import connect, run_on_cluster
from dipa_cli.loop.plan import (
    STEPS,
    RunConfig,
    RunSpec,
    add_run_time,
    check_settings_unchanged,
    computes,
    missing_steps,
    plan_runs,
    read_experiment,
    read_preregistration,
    record_experiment,
    record_protocol,
    run_settings,
    run_step,
    run_steps_done,
    train_together,
)


def execute_run(run: RunSpec, config: RunConfig, root: Path, report: Callable[[str], None]) -> dict:
    """Every missing step of one run, in Alg. 1's order; returns the run's timing per step."""
    seconds, failures = execute_group([(run, config)], root.parent, report)
    if failures:
        raise failures[0][1]
    return seconds


def execute_group(group: Sequence[tuple[RunSpec, RunConfig]], out: Path,
                  report: Callable[[str], None]) -> tuple[dict, list[tuple[str, Exception]]]:
    """Every missing step of the runs of ``group`` (runs of one cell), iteration by iteration
    and step by step in Alg. 1's order, the runs due for training trained together. A run that
    fails is left out of the group's later steps (it resumes next time) and the others go on;
    a failed joint training is retried run by run, so that only the failing run stops. Returns
    the timing per step summed over the runs, and the failures."""
    seconds = {step: 0.0 for step in STEPS}
    missing = {run.name: set(missing_steps(run, config, out / run.name)) for run, config in group}
    failures: list[tuple[str, Exception]] = []
    failed: set[str] = set()

    def spent(run: RunSpec, step: str, took: float) -> None:
        seconds[step] += took
        add_run_time(out / run.name, step, took)

    for k in range(1, max(config.iterations for _, config in group) + 1):
        for step in STEPS:
            due = [(run, config) for run, config in group if (k, step) in missing[run.name] and run.name not in failed]
            for run, _ in due:
                if not computes(run, step):
                    report(f"{run.name} iter {k} {step} (none for {run.method})")
            due = [(run, config) for run, config in due if computes(run, step)]
            if step == "train" and len(due) > 1:
                start = time.perf_counter()
                try:
                    train_together(due, out, k)
                except Exception:  # noqa: BLE001 - each run is trained alone next, to find which fails
                    pass
                else:
                    for run, _ in due:
                        spent(run, step, (time.perf_counter() - start) / len(due))
                        report(f"{run.name} iter {k} {step}")
                    continue
            for run, config in due:
                start = time.perf_counter()
                try:
                    run_step(run, config, out / run.name, k, step)
                except Exception as err:  # noqa: BLE001 - the group's other runs go on
                    failures.append((run.name, err))
                    failed.add(run.name)
                    continue
                spent(run, step, time.perf_counter() - start)
                report(f"{run.name} iter {k} {step}")
    return seconds, failures


def _worker(group: list[tuple[RunSpec, RunConfig]], out: Path, queue) -> tuple[dict, list[str]]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    seconds, failures = execute_group(group, out, queue.put)
    return seconds, [f"{name}: {err}" for name, err in failures]


def plan_groups(plan: list[tuple[RunSpec, RunConfig]], stack: int,
                workers: int) -> list[list[tuple[RunSpec, RunConfig]]]:
    """The runs of ``plan`` in groups of one cell each (same task, method variant, task variant
    and settings), of at most ``stack`` runs and near-equal sizes, small enough that there are
    at least ``workers`` groups when there are that many runs; in the plan's order (longest
    first) by each group's first run."""
    size = max(1, min(stack, -(-len(plan) // workers)))
    cells: dict[str, list] = {}
    for run, config in plan:
        key = json.dumps([run.task, run.method, *run.variant_parts, run.task_options, run_settings(config),
                          config.decodings], sort_keys=True, default=str)
        cells.setdefault(key, []).append((run, config))
    groups = []
    for members in cells.values():
        count = -(-len(members) // size)
        bounds = [round(i * len(members) / count) for i in range(count + 1)]
        groups += [members[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])]
    position = {run.name: i for i, (run, _) in enumerate(plan)}
    return sorted(groups, key=lambda group: position[group[0][0].name])


def run_experiment(configs: RunConfig | Sequence[RunConfig],
                   progress: Callable[[str, int, int], None] | None = None, preregistered: Path | None = None) -> dict:
    """Run (or resume) every run of one grid or several (in one pool, so no grid waits for
    another's last run), after recording the start's protocol (``record_protocol``, compared with
    ``preregistered`` if given); returns wall time and per-step time totals and the differences
    from the pre-registered protocol."""
    from dipa_cli.loop.steps import record_unlisted_checkpoints

    configs = [configs] if isinstance(configs, RunConfig) else list(configs)
    if not configs or len({Path(c.out) for c in configs}) != 1:
        raise DipaError("the grids of one experiment must share one output folder")
    out = Path(configs[0].out)
    planned = read_preregistration(preregistered) if preregistered is not None else None
    plan = plan_runs(configs)
    check_settings_unchanged(read_experiment(out), plan)
    cluster = connect(configs[0].cluster) if configs[0].cluster else None  # before anything is recorded
    for config in configs:
        record_experiment(config)
    protocol = record_protocol(configs, planned, preregistered)
    for run, _ in plan:
        record_unlisted_checkpoints(out / run.name)
    total = sum(c.iterations for _, c in plan) * len(STEPS)
    already = sum(len(run_steps_done(out / r.name, r, c)) for r, c in plan)
    count = already
    if progress:
        progress("resumed" if already else "started", count, total)
    started = time.perf_counter()

    def report(message: str) -> None:
        nonlocal count
        count += 1
        if progress:
            progress(message, count, total)

    try:
        if cluster:
            seconds, failures, execution = run_on_cluster(cluster, plan, out, configs[0], report)
        else:
            seconds, failures, execution = _run_on_processes(plan, out, configs[0].workers, configs[0].stack, report)
    except KeyboardInterrupt:
        raise StudyInterrupted(f"interrupted: the workers were stopped; the {count} of {total} steps done are kept "
                               f"(a step cut short is redone); run the same command again to resume") from None
    summary = {"wall_seconds": time.perf_counter() - started, "step_seconds": seconds, "runs": len(plan),
               "steps_done_before": already, "steps_total": total, **execution}
    timing = out / EXPERIMENT_TIMING
    history = paths.read_json(timing) if timing.exists() else []
    if not isinstance(history, list):
        raise DipaError(f"{timing} is not a list of invocations' timings; move it aside")
    write_bytes_atomic(timing, dumps_json(history + [summary]))
    if planned is not None:
        summary["protocol_differences"] = protocol["preregistered"]["differences"]
    if failures:
        raise DipaError(f"{len(failures)} of {len(plan)} runs failed (run again to resume): {failures[0]}")
    return summary


class StudyInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped a study; its message says what was kept and how to resume."""


def _ignore_sigint() -> None:
    """Workers and the queue's manager leave Ctrl-C to the main process, which stops them."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_on_processes(plan: list[tuple[RunSpec, RunConfig]], out: Path, workers: int | None, stack: int,
                      report: Callable[[str], None]) -> tuple[dict, list[str], dict]:
    """Every run in a pool of local processes, each group of runs (``plan_groups``) in one;
    returns the seconds per step, the failed runs' messages and the pool's size."""
    seconds = {step: 0.0 for step in STEPS}
    failures = []
    workers = max(1, min(len(plan), workers or os.cpu_count() or 1))
    groups = plan_groups(plan, stack, workers)
    workers = min(workers, len(groups))
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: torch and MuJoCo are not fork-safe
    manager = SyncManager(ctx=ctx)
    manager.start(_ignore_sigint)
    with manager:
        queue = manager.Queue()

        def drain() -> None:
            while not queue.empty():
                report(queue.get())

        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_ignore_sigint) as pool, \
                _killed_on_interrupt(pool):
            pending = {pool.submit(_worker, group, out, queue): group for group in groups}
            while pending:
                drain()
                for f in [f for f in pending if f.done()]:
                    group = pending.pop(f)
                    try:
                        group_seconds, group_failures = f.result()
                    except Exception as err:  # the other groups go on; this one resumes next time
                        failures += [f"{run.name}: {err}" for run, _ in group]
                        continue
                    failures += group_failures
                    for step, s in group_seconds.items():
                        seconds[step] += s
                time.sleep(0.1)
            drain()
    return seconds, failures, {"workers": workers, "groups": len(groups)}


@contextlib.contextmanager
def _killed_on_interrupt(pool: ProcessPoolExecutor):
    """On Ctrl-C, kill the pool's workers at once (every step's output lands atomically, so a
    step cut short is simply redone) instead of waiting for their runs to end; a second Ctrl-C
    while they are stopped is ignored."""
    import signal

    try:
        yield
    except KeyboardInterrupt:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            for process in list((getattr(pool, "_processes", None) or {}).values()):
                process.kill()
            pool.shutdown(wait=True, cancel_futures=True)
        finally:
            signal.signal(signal.SIGINT, previous)
        raise


