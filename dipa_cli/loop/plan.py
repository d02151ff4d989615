"""The plan of ``dipa run``: its runs (``RunSpec``), its configuration (``RunConfig``), Alg. 1's
four steps of a run (``run_step``: collect, train, Σ, evaluate) and what of them is missing, and
the experiment's record; both executors, local processes (``loop.run``) and Ray
(``loop.cluster``), run the steps of this plan.

Every step's output marks it done (a collected iteration's episode count, the run's seed in the
iteration's checkpoint set, a Σ entry, an evaluation's ``metrics.json``), so a run killed and
started again redoes nothing that completed.
"""

from __future__ import annotations

import itertools
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

from dipa_cli import limits
from dipa_cli.artifacts import EXPERIMENT_FILE, PROTOCOL_FILE, metrics_path, run_timing_path
from dipa_cli.dataset import paths
from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.limits import check_range
from dipa_cli.methods import (
    DEFAULT_OR_DECODING,
    LEGACY_SIGMA_MASKS,
    OR_DECODINGS,
    SIGMA_ESTIMATES,
    SIGMA_MASKS,
    Takeover,
    get_method,
)
from dipa_cli.rollout.evaluate import STALL_STEPS

STEPS = ("collect", "train", "disturbance", "evaluate")
EXECUTION = ("workers", "stack", "cluster", "shared_filesystem")
"""Where a study's steps run: not part of what it computes, so not recorded with it."""


@dataclass(frozen=True)
class RunSpec:
    """One (method variant, task variant, seed) run; its name is its folder."""

    task: str
    method: str
    mask: str | None
    task_options: dict[str, Any]
    seed: int
    or_decoding: str | None = None
    """The Σ update's o^R decoding when not the default (``methods.OR_DECODINGS``)."""
    held_out: bool = False
    """Σ cross-fitted by episode instead of in-sample."""

    @property
    def variant_parts(self) -> list[str]:
        return [p for p in (self.mask, self.or_decoding, "held-out" if self.held_out else None) if p]

    @property
    def name(self) -> str:
        parts = [self.task, "+".join([self.method, *self.variant_parts])]
        parts += [f"{k}-{v}" for k, v in sorted(self.task_options.items())]
        return "_".join(parts + [f"seed-{self.seed}"])

    @property
    def label(self) -> str:
        """The method variant as reports show it."""
        return self.method + (f" ({', '.join(self.variant_parts)})" if self.variant_parts else "")


def parse_method_entry(entry: str) -> tuple[str, str | None, str | None, bool]:
    """``METHOD[:PART]...`` → (method, Σ mask, o^R decoding, held-out), each PART a Σ mask
    (``methods.SIGMA_MASKS``), an o^R decoding (``methods.OR_DECODINGS``) or ``in-sample`` /
    ``held-out``; the default decoding and in-sample are dropped, so they name the plain run.
    ``dipa:own-previous:held-out`` is DIPA with Σ cross-fitted and o^R from its own previous
    predictions."""
    name, *parts = entry.split(":")
    method = get_method(name)
    kinds: dict[str, str] = {}
    for part in parts:
        kind = ("mask" if part in SIGMA_MASKS or part in LEGACY_SIGMA_MASKS else "o^R decoding"
                if part in OR_DECODINGS else "estimate" if part in SIGMA_ESTIMATES else None)
        if kind is None:
            raise DipaError(f"{entry!r}: {part!r} is neither a Σ mask ({', '.join(SIGMA_MASKS)}), an o^R decoding "
                            f"({', '.join(OR_DECODINGS)}) nor an estimate ({', '.join(SIGMA_ESTIMATES)})")
        if kind in kinds:
            raise DipaError(f"{entry!r} names two {kind}s, {kinds[kind]!r} and {part!r}")
        kinds[kind] = part
    if kinds and not method.disturbance:
        raise DipaError(f"method {name!r} injects no disturbance; a Σ {next(iter(kinds))} does not apply")
    method = method.with_mask(kinds.get("mask"))
    decoding = kinds.get("o^R decoding")
    if decoding and not (method.partial_automation and method.sigma_uses_mode_policy):
        raise DipaError(f"the Σ of method {name!r} does not use the mode policy; an o^R decoding does not apply")
    return (name, kinds.get("mask"), None if decoding == DEFAULT_OR_DECODING else decoding,
            kinds.get("estimate") == "held-out")


@dataclass
class RunConfig:
    task: str
    methods: list[str]
    """Method names, each optionally with a Σ mask, o^R decoding and estimate (``parse_method_entry``):
    ``dipa``, ``dipa:union-recorded``, ``dipa:own-previous:held-out``."""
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
            try:
                methods.append(get_method(parse_method_entry(m)[0]))
            except ValueError as err:
                raise DipaError(str(err)) from None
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
            name, mask, decoding, held_out = parse_method_entry(m)
            out.append(RunSpec(task=self.task, method=name, mask=mask, task_options=options, seed=seed,
                               or_decoding=decoding, held_out=held_out))
        return out


def evaluation_name(iteration: int, decoding: str) -> str:
    return f"iter-{iteration:03d}" + ("_free" if decoding == "free" else "")


def run_steps_done(root: Path, run: RunSpec, config: RunConfig) -> list[tuple[int, str]]:
    """The (iteration, step) pairs of ``run`` whose outputs are already complete."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.checkpoints import set_seeds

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
        if all(metrics_path(root, evaluation_name(k, d)).exists() for d in config.decodings):
            done.append((k, "evaluate"))
    return done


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
        update_disturbance_iteration(DisturbanceConfig(dataset=root, iteration=k, mask=run.mask, held_out=run.held_out,
                                                       or_decoding=run.or_decoding or DEFAULT_OR_DECODING))
    else:
        for decoding in config.decodings:
            evaluate(EvaluateConfig(dataset=root, iteration=k, episodes=config.episodes_tested(k),
                                    constrained=decoding == "constrained", seed=run.seed, workers=1,
                                    name=evaluation_name(k, decoding), stall_steps=config.stall_steps))


def add_run_time(root: Path, step: str, seconds: float) -> None:
    """Accumulate wall time per step in ``<run>/dipa/timing.json`` (read by the report)."""
    path = run_timing_path(root)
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
    entry = {**_settings_entry(config), "runs": [r.name for r in config.runs()]}
    # The same grid resumed with the folder named another way (relative, absolute, moved to
    # another machine) is the same invocation: ``out`` is where it was first run from.
    if not any(isinstance(known, dict) and _without_out(known) == _without_out(entry)
               for known in existing["invocations"]):
        existing["invocations"].append(entry)
    Path(config.out).mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(Path(config.out) / EXPERIMENT_FILE, dumps_json(existing))


def _settings_entry(config: RunConfig) -> dict:
    """A grid's settings as the experiment and protocol records keep them (JSON values)."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in _recorded(config).items() if k not in EXECUTION}


def read_preregistration(path: Path) -> dict:
    """A pre-registered protocol: a JSON object with ``settings`` (a grid's settings as
    ``protocol.json`` records them, or a list of them, one per grid; the keys it names are
    compared), optionally ``code`` (a git describe, commit or its prefix, or a version) and
    ``comparisons`` (``report.claims.claims_from_record``), which the study's report then decides
    instead of the task's own claims. Read as untrusted input (``paths.read_json``)."""
    try:
        record = paths.read_json(Path(path).resolve())  # a link the user made to the file is followed, once
    except DipaError as err:
        raise DipaError(f"cannot read the pre-registered protocol {path}: {err}") from None
    settings = record.get("settings") if isinstance(record, dict) else None
    grids = [settings] if isinstance(settings, dict) else settings
    if not (isinstance(grids, list) and grids and all(isinstance(g, dict) for g in grids)
            and isinstance(record.get("code", ""), str)):
        raise DipaError(f"{path} is not a pre-registered protocol: it needs \"settings\", an object of a grid's "
                        f"settings (or a list of them), and \"code\", if any, a string")
    comparisons = record.get("comparisons")
    if comparisons is not None:
        from dipa_cli.report.claims import claims_from_record

        try:
            claims_from_record(comparisons)
        except ValueError as err:
            raise DipaError(f"{path}: {err}") from None
    return {"settings": grids, "code": record.get("code"), "comparisons": comparisons}


def protocol_differences(preregistered: dict, entry: dict) -> list[str]:
    """Every difference between a pre-registered protocol and a start's protocol record: the
    code when the pre-registration names it, the number of grids, and each setting it names but
    ``out`` (where the study was started is no part of what it computes)."""
    differences = []
    code, ran = preregistered["code"], entry["code"]
    if code and not (code in (ran["describe"], ran["version"]) or (ran["commit"] or "").startswith(code)):
        differences.append(f"code: pre-registered {code}, run {ran['describe'] or ran['version']}")
    planned, grids = preregistered["settings"], entry["settings"]
    if len(planned) != len(grids):
        differences.append(f"grids: {len(planned)} pre-registered, {len(grids)} run")
    for number, (before, now) in enumerate(zip(planned, grids), 1):
        prefix = f"grid {number}: " if len(planned) > 1 else ""
        for key, value in _without_out(before).items():
            if key not in now:
                differences.append(f"{prefix}{key}: pre-registered {json.dumps(value)}, not a setting of the run")
            elif json.loads(json.dumps(value)) != now[key]:
                differences.append(f"{prefix}{key}: pre-registered {json.dumps(value)}, run {json.dumps(now[key])}")
    return differences


def record_protocol(configs: Sequence[RunConfig], planned: dict | None = None, source: Path | None = None) -> dict:
    """Add this start's protocol to the experiment folder's ``protocol.json``: the start time,
    the command line, the code (``provenance.code_version``), every grid's settings and, with a
    pre-registered protocol (``read_preregistration`` of the file ``source``), every difference
    from it."""
    from dipa_cli.report.provenance import code_version

    out = Path(configs[0].out)
    entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": shlex.join(sys.argv),
             "code": code_version(), "settings": json.loads(json.dumps([_settings_entry(c) for c in configs]))}
    if planned is not None:
        entry["preregistered"] = {"file": str(source), "differences": protocol_differences(planned, entry),
                                  **({"comparisons": planned["comparisons"]} if planned.get("comparisons") else {})}
    path = out / PROTOCOL_FILE
    record = paths.read_json(path) if path.exists() else {"format": "dipa-protocol", "starts": []}
    if not (isinstance(record, dict) and record.get("format") == "dipa-protocol"
            and isinstance(record.get("starts"), list)):
        raise DipaError(f"{path} is not a dipa protocol record; move it aside")
    record["starts"].append(entry)
    write_bytes_atomic(path, dumps_json(record))
    return entry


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


def run_settings(config: RunConfig) -> tuple:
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
            if run_settings(other) != run_settings(config):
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


def parse_methods(spec: str) -> list[str]:
    """``"dipa,dipa:predicted,bc"`` → the method entries (checked by ``RunConfig``)."""
    return [m.strip() for m in spec.split(",") if m.strip()]
