"""``run_experiment``: Alg. 1 for every (method, task variant, seed), resumable and parallel.

    dipa run --task pick_place --methods dipa,bc --iterations 5 --episodes 10 --runs 3 --objects 1 --objects 2

Each run is one normal dipa dataset under the experiment folder, so the single commands can
inspect or continue it. Every step's output marks it done (a collected iteration's episode
count, the run's seed in the iteration's checkpoint set, a Σ entry, an evaluation's
``metrics.json``), so a run killed and started again redoes nothing that completed.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing.managers import SyncManager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

from dipa_cli import limits
from dipa_cli.dataset import paths
from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.limits import check_range
from dipa_cli.methods import Takeover, get_method
from dipa_cli.rollout.evaluate import STALL_STEPS

STEPS = ("collect", "train", "disturbance", "evaluate")
EXECUTION = ("workers", "stack", "cluster", "shared_filesystem")
"""Where a study's steps run: not part of what it computes, so not recorded with it."""
EXPERIMENT_FILE = "experiment.json"


@dataclass(frozen=True)
class RunSpec:
    """One (method variant, task variant, seed) run; its name is its folder."""

    task: str
    method: str
    mask: str | None
    task_options: dict[str, Any]
    seed: int

    @property
    def name(self) -> str:
        parts = [self.task, self.method + (f"+{self.mask}" if self.mask else "")]
        parts += [f"{k}-{v}" for k, v in sorted(self.task_options.items())]
        return "_".join(parts + [f"seed-{self.seed}"])

    @property
    def label(self) -> str:
        """The method variant as reports show it."""
        return self.method + (f" ({self.mask})" if self.mask else "")


@dataclass
class RunConfig:
    task: str
    methods: list[str]
    """Method names, each optionally with a Σ mask: ``dipa``, ``dipa:union-recorded``."""
    out: Path
    iterations: int = 5
    episodes: int = 10
    seeds: int = 3
    first_seed: int = 0
    task_grid: dict[str, list] = field(default_factory=dict)
    """Task option → values; runs cover the product (e.g. n_objects: [1, 2, 3])."""
    test_episodes: int = 10
    """Test episodes per training seed at every iteration but the last."""
    final_test_episodes: int | None = None
    """Test episodes at the last iteration, the one a study's verdicts read [default: test_episodes]."""
    decodings: list[str] = field(default_factory=lambda: ["constrained"])
    """Mode decodings to evaluate each iteration with: constrained and/or free."""
    train: dict = field(default_factory=dict)
    """``TrainConfig`` fields for every run."""
    stall_steps: int = STALL_STEPS
    """Evaluation: end an episode as failed after this many steps standing still; 0 never."""
    takeover: dict = field(default_factory=dict)
    """The takeover methods' gate for every run: ``margin`` and/or ``handback_steps`` (``methods.Takeover``)
    [default: each method's own]."""
    workers: int | None = None
    stack: int = 10
    """Local runs of one cell (method variant and task variant, consecutive seeds) go through
    their steps together in groups of at most this many, one group per worker, so that their
    networks train as one stack (``learning.train.train_systems``, each exactly as alone); 1
    runs each alone. Groups are made smaller when there would be fewer than workers."""
    cluster: str | None = None
    """Run the steps on a Ray cluster (``loop.cluster``): ``ray`` (the cluster RAY_ADDRESS names,
    else the one this machine belongs to) or ``ray://HOST:PORT``; None: local processes."""
    shared_filesystem: bool = False
    """On a cluster: every node sees the experiment folder at the same path, and steps write
    in place; otherwise each step's files travel to its node and back."""

    def __post_init__(self):
        if not self.methods:
            raise DipaError("no method given; name one or more, e.g. --methods dipa,bc")
        methods = []
        for m in self.methods:
            name, _, mask = m.partition(":")
            try:
                method = get_method(name)
                if mask:
                    method.with_mask(mask)
            except ValueError as err:
                raise DipaError(str(err)) from None
            methods.append(method)
        if set(self.decodings) - {"constrained", "free"} or not self.decodings:
            raise DipaError(f"decodings must be constrained and/or free, got {self.decodings}")
        check_range("iterations", self.iterations, 1, limits.MAX_ITERATIONS)
        check_range("episodes", self.episodes, 1, limits.MAX_EPISODES)
        check_range("test episodes", self.test_episodes, 1, limits.MAX_EPISODES)
        if self.final_test_episodes is not None:
            check_range("final test episodes", self.final_test_episodes, 1, limits.MAX_EPISODES)
        check_range("seeds", self.seeds, 1, limits.MAX_SEEDS)
        check_range("the first seed", self.first_seed, 0, limits.MAX_SEED - self.seeds)
        check_range("stall steps", self.stall_steps, 0, limits.MAX_EPISODE_FRAMES)
        if self.workers is not None:
            check_range("workers", self.workers, 1, limits.MAX_WORKERS)
        check_range("stack", self.stack, 1, limits.MAX_SEEDS)
        if self.cluster is not None and self.cluster != "ray" and not self.cluster.startswith("ray://"):
            raise DipaError(f"--cluster takes ray or ray://HOST:PORT, got {self.cluster!r}")
        if self.shared_filesystem and self.cluster is None:
            raise DipaError("a shared filesystem is a cluster's; name the cluster with --cluster")
        if "epochs" in self.train:
            check_range("epochs", self.train["epochs"], 1, limits.MAX_EPOCHS)
        if "patience" in self.train:
            check_range("patience", self.train["patience"], 0, limits.MAX_EPOCHS)
        if self.takeover:
            unknown = sorted(set(self.takeover) - {"margin", "handback_steps"})
            if unknown:
                raise DipaError(f"unknown takeover setting {unknown[0]!r}; there are margin and handback_steps")
            if not any(m.takeover for m in methods):
                raise DipaError("a takeover margin or hand-back steps apply to takeover methods only "
                                "(hg-dipa, hg-dipa-disturbed)")
            Takeover(**self.takeover)
        empty = [k for k, values in self.task_grid.items() if not values]
        if empty:
            raise DipaError(f"the task option {empty[0]} has no values")
        self._check_task_variants(methods)

    def _check_task_variants(self, methods) -> None:
        """Every (method, task variant) builds its task, so no run fails on its options later."""
        from dipa_cli.rollout.collect import resolve_task

        keys = sorted(self.task_grid)
        for values in itertools.product(*(self.task_grid[k] for k in keys)):
            for method in {m.partial_automation: m for m in methods}.values():
                resolve_task(self.task, dict(zip(keys, values)), method)

    def episodes_tested(self, iteration: int) -> int:
        if iteration == self.iterations and self.final_test_episodes is not None:
            return self.final_test_episodes
        return self.test_episodes

    def runs(self) -> list[RunSpec]:
        keys = sorted(self.task_grid)
        grid = [dict(zip(keys, values)) for values in itertools.product(*(self.task_grid[k] for k in keys))]
        out = []
        for m, options, seed in itertools.product(self.methods, grid, range(self.first_seed,
                                                                          self.first_seed + self.seeds)):
            name, _, mask = m.partition(":")
            out.append(RunSpec(task=self.task, method=name, mask=mask or None, task_options=options, seed=seed))
        return out


def evaluation_name(iteration: int, decoding: str) -> str:
    return f"iter-{iteration:03d}" + ("_free" if decoding == "free" else "")


def run_steps_done(root: Path, run: RunSpec, config: RunConfig) -> list[tuple[int, str]]:
    """The (iteration, step) pairs of ``run`` whose outputs are already complete."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.checkpoints import set_seeds
    from dipa_cli.rollout.evaluate import evaluations_dir

    done = []
    if not (root / "meta" / "info.json").exists():
        return done
    ds = DipaDataset.open(root)
    method = get_method(run.method)
    for k in range(1, config.iterations + 1):
        if sum(1 for e in ds.episodes_meta if e["iteration"] == k) >= config.episodes:
            done.append((k, "collect"))
        if run.seed in set_seeds(root, k):
            done.append((k, "train"))
        if not method.disturbance or ds.sigma(k + 1) is not None:
            done.append((k, "disturbance"))
        if all((evaluations_dir(root) / evaluation_name(k, d) / "metrics.json").exists() for d in config.decodings):
            done.append((k, "evaluate"))
    return done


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


def train_together(due: Sequence[tuple[RunSpec, RunConfig]], out: Path, k: int) -> None:
    """The train step of several runs at iteration k, their networks as one stack."""
    from dipa_cli.loop.steps import train_iterations

    train_iterations([_train_config(run, config, out / run.name, k) for run, config in due])


def _train_config(run: RunSpec, config: RunConfig, root: Path, k: int):
    from dipa_cli.loop.steps import TrainIterationConfig

    return TrainIterationConfig(dataset=root, iteration=k, seeds=1, first_seed=run.seed, train=dict(config.train))


def computes(run: RunSpec, step: str) -> bool:
    """False for the Σ step of a method without a disturbance: it is only counted."""
    return step != "disturbance" or get_method(run.method).disturbance


def missing_steps(run: RunSpec, config: RunConfig, root: Path) -> list[tuple[int, str]]:
    """The (iteration, step) pairs of ``run`` still to do, in Alg. 1's order."""
    done = set(run_steps_done(root, run, config))
    return [(k, step) for k in range(1, config.iterations + 1) for step in STEPS if (k, step) not in done]


def run_step(run: RunSpec, config: RunConfig, root: Path, k: int, step: str) -> None:
    """One step of ``run``: its outputs land in the dataset at ``root``."""
    from dipa_cli.loop.steps import DisturbanceConfig, train_iteration, update_disturbance_iteration
    from dipa_cli.rollout.collect import CollectConfig, collect
    from dipa_cli.rollout.evaluate import EvaluateConfig, evaluate

    if step == "collect":
        gate = dict(takeover_margin=config.takeover.get("margin"), handback_steps=config.takeover.get("handback_steps")
                    ) if get_method(run.method).takeover else {}
        collect(CollectConfig(task=run.task, iteration=k, dataset=root, episodes=config.episodes
                              - _episodes_in(root, k), method=run.method, task_options=run.task_options,
                              seed=run.seed, **gate))
    elif step == "train":
        train_iteration(_train_config(run, config, root, k))
    elif step == "disturbance":
        update_disturbance_iteration(DisturbanceConfig(dataset=root, iteration=k, mask=run.mask))
    else:
        for decoding in config.decodings:
            evaluate(EvaluateConfig(dataset=root, iteration=k, episodes=config.episodes_tested(k),
                                    constrained=decoding == "constrained", seed=run.seed, workers=1,
                                    name=evaluation_name(k, decoding), stall_steps=config.stall_steps))


def add_run_time(root: Path, step: str, seconds: float) -> None:
    """Accumulate wall time per step in ``<run>/dipa/timing.json`` (read by the report)."""
    path = root / "dipa" / "timing.json"
    timing = paths.read_json(path) if path.exists() else {s: 0.0 for s in STEPS}
    if not (isinstance(timing, dict) and all(isinstance(v, (int, float)) for v in timing.values())):
        raise DipaError(f"{path} is not a table of seconds; move it aside to resume")
    timing[step] = timing.get(step, 0.0) + seconds
    write_bytes_atomic(path, dumps_json(timing))


def _episodes_in(root: Path, k: int) -> int:
    if not (root / "meta" / "info.json").exists():
        return 0
    from dipa_cli.dataset import DipaDataset

    return sum(1 for e in DipaDataset.open(root).episodes_meta if e["iteration"] == k)


def _worker(group: list[tuple[RunSpec, RunConfig]], out: Path, queue) -> tuple[dict, list[str]]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    seconds, failures = execute_group(group, out, queue.put)
    return seconds, [f"{name}: {err}" for name, err in failures]


def plan_groups(plan: list[tuple[RunSpec, RunConfig]], stack: int, workers: int) -> list[list[tuple[RunSpec, RunConfig]]]:
    """The runs of ``plan`` in groups of one cell each (same task, method variant, task variant
    and settings), of at most ``stack`` runs and near-equal sizes, small enough that there are
    at least ``workers`` groups when there are that many runs; in the plan's order (longest
    first) by each group's first run."""
    size = max(1, min(stack, -(-len(plan) // workers)))
    cells: dict[str, list] = {}
    for run, config in plan:
        key = json.dumps([run.task, run.method, run.mask, run.task_options, _run_settings(config),
                          config.decodings], sort_keys=True, default=str)
        cells.setdefault(key, []).append((run, config))
    groups = []
    for members in cells.values():
        count = -(-len(members) // size)
        bounds = [round(i * len(members) / count) for i in range(count + 1)]
        groups += [members[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:])]
    position = {run.name: i for i, (run, _) in enumerate(plan)}
    return sorted(groups, key=lambda group: position[group[0][0].name])


def read_experiment(out: Path) -> dict:
    """``out``'s experiment record: empty for a new or empty folder; refuses a folder that is
    something else (a dataset, a folder of other files) and a damaged record."""
    path = out / EXPERIMENT_FILE
    fresh = {"format": "dipa-experiment", "invocations": []}
    if out.exists() and not out.is_dir():
        raise DipaError(f"{out} is not a folder; --out names the experiment folder")
    if not path.exists():
        if out.exists() and any(out.iterdir()):
            raise DipaError(f"{out} holds files but no {EXPERIMENT_FILE}: not an experiment folder; "
                            f"choose a new or empty --out")
        return fresh
    existing = paths.read_json(path)
    if not (isinstance(existing, dict) and existing.get("format") == fresh["format"]
            and isinstance(existing.get("invocations"), list)):
        raise DipaError(f"{path} is not a dipa experiment record")
    return existing


def record_experiment(config: RunConfig) -> None:
    """Add this invocation's configuration to ``experiment.json`` (an experiment folder can
    gather several grids, e.g. the N sweep and the threshold sweep)."""
    existing = read_experiment(Path(config.out))
    entry = {k: (str(v) if isinstance(v, Path) else v) for k, v in _recorded(config).items() if k not in EXECUTION}
    entry["runs"] = [r.name for r in config.runs()]
    # The same grid resumed with the folder named another way (relative, absolute, moved to
    # another machine) is the same invocation: ``out`` is where it was first run from.
    if not any(isinstance(known, dict) and _without_out(known) == _without_out(entry)
               for known in existing["invocations"]):
        existing["invocations"].append(entry)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(Path(config.out) / EXPERIMENT_FILE, dumps_json(existing))


def _without_out(entry: dict) -> dict:
    return {k: v for k, v in entry.items() if k != "out"}


SETTINGS = ("episodes", "test_episodes", "final_test_episodes", "train", "stall_steps", "takeover")
"""What a run's stored results depend on, besides its own (method, task variant, seed) and the
number of iterations (more iterations extend a run; they do not change what it holds)."""


def check_settings_unchanged(experiment: dict, plan: list[tuple[RunSpec, RunConfig]]) -> None:
    """Refuse to continue a run of the experiment under settings other than those it was run
    with: resuming would mix, e.g., episodes collected at two sizes in one dataset."""
    recorded = {name: invocation for invocation in experiment["invocations"]
                for name in invocation.get("runs", [])}
    for run, config in plan:
        before = recorded.get(run.name)
        if before is None:
            continue
        now = json.loads(json.dumps(_recorded(config), default=str))
        changed = [key for key in SETTINGS if before.get(key) != now.get(key)]
        if changed:
            key = changed[0]
            raise DipaError(f"{run.name} was run with {key} = {before.get(key)!r}, this call asks for "
                            f"{now.get(key)!r}: a run keeps its settings (more iterations, seeds, methods or "
                            f"task variants only add work); choose another --out to change them")


def _recorded(config: RunConfig) -> dict:
    """The configuration as ``experiment.json`` records it; the takeover gate only where it was
    set, so that experiments recorded before it existed resume unchanged."""
    entry = asdict(config)
    if not entry["takeover"]:
        del entry["takeover"]
    return entry


def _run_settings(config: RunConfig) -> tuple:
    """What a run's results depend on besides its own (method, task variant, seed)."""
    return (config.iterations, *(getattr(config, key) for key in SETTINGS))


def plan_runs(configs: Sequence[RunConfig]) -> list[tuple[RunSpec, RunConfig]]:
    """Every distinct run of the grids with the configuration it runs under, longest first.

    A run that two grids share (the same folder) runs once, evaluated with the union of their
    decodings; any other difference between them is refused. Longest first (by the task's step
    limit): the last runs to start are short, so the workers finish together."""
    from dipa_cli.tasks.registry import load_task

    planned: dict[str, tuple[RunSpec, RunConfig]] = {}
    for config in configs:
        for run in config.runs():
            if run.name not in planned:
                planned[run.name] = (run, config)
                continue
            other = planned[run.name][1]
            if _run_settings(other) != _run_settings(config):
                raise DipaError(f"run {run.name} is in two grids with different settings")
            decodings = sorted(set(other.decodings) | set(config.decodings), key=["constrained", "free"].index)
            planned[run.name] = (run, replace(other, decodings=decodings))
    limits: dict[tuple, int] = {}

    def step_limit(run: RunSpec) -> int:
        key = (run.task, tuple(sorted(run.task_options.items())))
        if key not in limits:
            limits[key] = load_task(run.task, **run.task_options).max_steps
        return limits[key]

    return sorted(planned.values(), key=lambda planned_run: -step_limit(planned_run[0]))


def run_experiment(configs: RunConfig | Sequence[RunConfig],
                   progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Run (or resume) every run of one grid or several (in one pool, so no grid waits for
    another's last run); returns wall time and per-step time totals."""
    from dipa_cli.loop.steps import record_unlisted_checkpoints

    configs = [configs] if isinstance(configs, RunConfig) else list(configs)
    if not configs or len({Path(c.out) for c in configs}) != 1:
        raise DipaError("the grids of one experiment must share one output folder")
    out = Path(configs[0].out)
    plan = plan_runs(configs)
    check_settings_unchanged(read_experiment(out), plan)
    for config in configs:
        record_experiment(config)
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
        if configs[0].cluster:
            from dipa_cli.loop.cluster import run_on_cluster

            seconds, failures, execution = run_on_cluster(plan, out, configs[0], report)
        else:
            seconds, failures, execution = _run_on_processes(plan, out, configs[0].workers, configs[0].stack, report)
    except KeyboardInterrupt:
        raise StudyInterrupted(f"interrupted: the workers were stopped; the {count} of {total} steps done are kept "
                               f"(a step cut short is redone); run the same command again to resume") from None
    summary = {"wall_seconds": time.perf_counter() - started, "step_seconds": seconds, "runs": len(plan),
               "steps_done_before": already, "steps_total": total, **execution}
    timing = out / "timing.json"
    history = paths.read_json(timing) if timing.exists() else []
    if not isinstance(history, list):
        raise DipaError(f"{timing} is not a list of invocations' timings; move it aside")
    write_bytes_atomic(timing, dumps_json(history + [summary]))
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


def parse_methods(spec: str) -> list[str]:
    """``"dipa,dipa:predicted,bc"`` → the method entries (checked by ``RunConfig``)."""
    return [m.strip() for m in spec.split(",") if m.strip()]
