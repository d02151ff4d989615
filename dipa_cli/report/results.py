"""Load what the commands stored — datasets' metadata, evaluations, rollouts — into plain
records for tables and figures. Reads JSON and parquet only (no torch, no simulator)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dipa_cli.artifacts import (
    EXPERIMENT_FILE,
    EXPERIMENT_TIMING,
    METRICS_FILE,
    PROTOCOL_FILE,
    checked_metrics,
    evaluations_dir,
    metrics_path,
    rollouts_path,
    run_timing_path,
)
from dipa_cli.errors import DipaError
from dipa_cli.methods import DEFAULT_OR_DECODING, METHODS, canonical_sigma_mask, recorded_or_decoding


@functools.cache
def task_type(name: str):
    """The class of the installed task ``name``, whose declarations the report follows (its
    ``variant_options``, ``variant_title``, ``drawing``); the base ``Task`` for a task not
    installed here."""
    from dipa_cli.tasks.base import Task, TaskConfigError
    from dipa_cli.tasks.registry import task_class

    try:
        return task_class(name)
    except TaskConfigError:
        return Task


@dataclass
class RunResult:
    """One dataset (one run of Alg. 1) and everything stored with it."""

    name: str
    root: Path
    task: str
    task_config: dict
    method: str
    mask: str | None
    """The Σ mask of its estimates, by its current name (``methods.canonical_sigma_mask``)."""
    seed: int | None
    """The training seed its evaluations name (``dipa run``'s run seed), if one."""
    state_names: list[str]
    action_names: list[str]
    modes: list[dict]
    sigma_history: list[dict]
    episodes: list[dict]
    evaluations: dict[str, dict] = field(default_factory=dict)
    """Evaluation name (``iter-001``, ``iter-001_free``, ...) → its metrics."""
    timing: dict[str, float] = field(default_factory=dict)
    workload: list[dict] = field(default_factory=list)
    """The NASA-TLX ratings of its human operators (``meta/dipa.json`` ``workload``)."""
    or_decoding: str | None = None
    """The o^R decoding of its estimates (``methods.recorded_or_decoding``) when they share one."""
    held_out: bool = False
    """Its estimates are cross-fitted by episode."""
    planned_iterations: int | None = None
    """The iterations the study asked of it (``experiment.json``); None outside a study."""

    @property
    def last_iteration(self) -> int | None:
        """The last iteration whose policies were evaluated."""
        return max(self.success_by_iteration(), default=None)

    @property
    def incomplete(self) -> bool:
        """Stopped before the last iteration its study asked for."""
        return self.planned_iterations is not None and (self.last_iteration or 0) < self.planned_iterations

    @property
    def label(self) -> str:
        parts = [self.mask if self.mask and self.mask != default_mask(self.method) else None,
                 self.or_decoding if self.or_decoding != DEFAULT_OR_DECODING else None,
                 "held-out" if self.held_out else None]
        parts = [p for p in parts if p]
        return self.method + (f" ({', '.join(parts)})" if parts else "")

    def variant_options(self) -> dict:
        """The task's ``variant_options`` with this run's values (None: not set)."""
        return {key: self.task_config.get(key) for key in task_type(self.task).variant_options}

    def variant(self) -> tuple:
        """The values that make this run's cell (``variant_options``)."""
        return tuple(self.variant_options().values())

    def variant_title(self) -> str:
        return task_type(self.task).variant_title(self.variant_options())

    def success_by_iteration(self, decoding: str = "constrained") -> dict[int, float]:
        """Iteration k → success rate of k's policies, on the task configuration collected with."""
        out = {int(m["iteration"]): float(m["success_rate"]) for m in self.evaluations_with(decoding)}
        return dict(sorted(out.items()))

    def outcomes_by_iteration(self, decoding: str = "constrained") -> dict[int, list[float]]:
        """Iteration k → the per-episode test outcomes (1 success, 0 failure) of k's policies."""
        out = {int(m["iteration"]): [float(e["success"]) for e in m["per_episode"]]
               for m in self.evaluations_with(decoding) if m["per_episode"]}
        return dict(sorted(out.items()))

    def evaluations_with(self, decoding: str = "constrained") -> list[dict]:
        return [m for m in self.evaluations.values()
                if m.get("constrained_decoding", True) == (decoding == "constrained")
                and m.get("task_config") == self.task_config]

    def final_evaluation(self, decoding: str = "constrained") -> tuple[str, dict] | None:
        """(name, metrics) of the evaluation of the last trained iteration."""
        found = [(name, m) for name, m in self.evaluations.items() if m in self.evaluations_with(decoding)]
        return max(found, key=lambda nm: nm[1]["iteration"]) if found else None

    def failed_final_modes(self, decoding: str = "constrained") -> dict[str, int]:
        """Mode name → number of failed test episodes of the final evaluation that ended in it
        (where a failure got stuck)."""
        final = self.final_evaluation(decoding)
        if final is None:
            return {}
        rollouts = load_rollouts(self, final[0])
        failed = {(r["training_seed"], r["episode"]) for r in final[1]["per_episode"] if not r["success"]}
        if rollouts is None or not failed:
            return {}
        seed, episode = rollouts.column("training_seed").to_numpy(), rollouts.column("episode").to_numpy()
        mode = rollouts.column("mode").to_numpy()
        last = np.flatnonzero(np.r_[(seed[1:] != seed[:-1]) | (episode[1:] != episode[:-1]), True])
        counts: dict[str, int] = {}
        for i in last:
            if (int(seed[i]), int(episode[i])) in failed:
                name = self.modes[int(mode[i])]["name"]
                counts[name] = counts.get(name, 0) + 1
        return counts

    def action_units(self) -> list[str]:
        """Each action dimension's unit, as the Σ estimates record it ("" where none does)."""
        for entry in self.sigma_history:
            dims = entry["provenance"].get("estimator", {}).get("per_dimension")
            if dims and len(dims) == len(self.action_names):
                return [d.get("unit") or "" for d in dims]
        return [""] * len(self.action_names)

    def sigma_by_unit(self) -> dict[int, tuple[dict[str, float], float, float]]:
        """Iteration k → (the sum of Σ_k's variances per unit of the action dimensions, the share
        of Σ_k from wrong mode predictions, the share from timing slips); each share is the mean
        over units of that unit's share, NaN where not recorded."""
        units = self.action_units()

        def per_unit(a) -> dict[str, float]:
            a = np.asarray(a, np.float64)
            diagonal = np.diag(a) if a.ndim == 2 else a
            sums: dict[str, float] = {}
            for unit, v in zip(units, diagonal):
                sums[unit] = sums.get(unit, 0.0) + float(v)
            return sums

        out = {}
        for entry in self.sigma_history:
            total = per_unit(entry["sigma"])
            shares = []
            for key in ("mode_error_part", "timing_slip_part"):
                part = entry["provenance"].get(key)
                ratios = [per_unit(part)[u] / t for u, t in total.items() if t > 0] if part is not None else []
                shares.append(float(np.mean(ratios)) if ratios else float("nan"))
            out[int(entry["iteration"])] = (total, *shares)
        return dict(sorted(out.items()))

    def final_sigma_per_dimension(self) -> list[dict] | None:
        """The last estimated Σ per action dimension (name, unit, variance, std), as its
        provenance records it; None when none does."""
        estimates = [e for e in self.sigma_history if e["provenance"].get("source") == "estimate"]
        if not estimates:
            return None
        return estimates[-1]["provenance"].get("estimator", {}).get("per_dimension")

    def manual_steps_per_episode(self) -> float:
        """The operator's manual actions per collected episode (``operator_manual_steps``)."""
        if not self.episodes:
            return float("nan")
        return float(np.mean([operator_manual_steps(e) for e in self.episodes]))

    def takeover_steps_by_iteration(self) -> dict[int, list[float]]:
        """Iteration k → the steps the operator acted on in each of its takeover episodes."""
        out: dict[int, list[float]] = {}
        for e in self.episodes:
            if "takeover" in e:
                out.setdefault(int(e["iteration"]), []).append(float(e["takeover"]["steps"]))
        return dict(sorted(out.items()))

    def operator_manual_steps_by_iteration(self) -> dict[int, list[float]]:
        """Iteration k → the operator's manual actions in each of its episodes."""
        out: dict[int, list[float]] = {}
        for e in self.episodes:
            out.setdefault(int(e["iteration"]), []).append(float(operator_manual_steps(e)))
        return dict(sorted(out.items()))


def operator_manual_steps(episode: dict) -> int:
    """The manual actions the operator gave in a collected episode (its ``meta/dipa.json``
    entry): every manual step of a demonstration, the manual steps of its takeovers in a
    takeover episode."""
    return episode["takeover"]["manual_steps"] if "takeover" in episode else episode["manual_steps"]


def default_mask(method: str) -> str | None:
    return METHODS[method].sigma_mask if method in METHODS else None


def load_runs(root: Path) -> list[RunResult]:
    """One dataset's records, every file checked as untrusted input (``DipaDataset.open``
    for the metadata; each evaluation's metrics for the fields the report reads): the run of
    its method, then one run per type of LeRobot policy evaluated on it (``lerobot-act``,
    trained on the same episodes, its evaluations made without partial automation)."""
    from dipa_cli.dataset import DipaDataset, paths

    ds = DipaDataset.open(root)
    meta = ds.meta
    estimates = [e["provenance"] for e in meta["sigma_history"] if e["provenance"].get("source") == "estimate"]
    masks = {canonical_sigma_mask(p.get("mask")) for p in estimates}
    decodings = {recorded_or_decoding(p) for p in estimates}
    evaluations = {}
    for metrics in sorted(evaluations_dir(root).glob(f"*/{METRICS_FILE}")):
        evaluations[metrics.parent.name] = checked_metrics(paths.read_json(metrics), metrics)
    timing_path = run_timing_path(root)
    timing = _checked_numbers(paths.read_json(timing_path), timing_path) if timing_path.exists() else {}
    lerobot: dict[str, dict[str, dict]] = {}
    for name in [n for n, m in evaluations.items() if "lerobot_policy" in m]:
        metrics = evaluations.pop(name)
        lerobot.setdefault(str(metrics.get("method")), {})[name] = metrics
    seed = _training_seed(evaluations)
    runs = [RunResult(name=root.name, root=root, task=meta["task"]["name"], task_config=meta["task"]["config"],
                      method=meta["method"] or "-", mask=next(iter(masks)) if len(masks) == 1 else None, seed=seed,
                      state_names=meta["state_names"], action_names=meta["action_names"], modes=meta["modes"],
                      sigma_history=meta["sigma_history"], episodes=meta["episodes"], evaluations=evaluations,
                      workload=meta.get("workload", []), timing=timing,
                      or_decoding=next(iter(decodings)) if len(decodings) == 1 else None,
                      held_out=bool(estimates) and all(p.get("estimate") == "held-out" for p in estimates))]
    for method, found in sorted(lerobot.items()):
        first = next(iter(found.values()))
        config, modes = first.get("task_config"), first.get("modes")
        if not (isinstance(config, dict) and isinstance(modes, list)
                and all(isinstance(m, dict) and isinstance(m.get("name"), str) for m in modes)):
            raise DipaError(f"{metrics_path(root, next(iter(found)))} lacks the task configuration "
                            f"or the mode table of a LeRobot policy's evaluation; run `dipa evaluate` again")
        runs.append(RunResult(name=f"{root.name} ({method})", root=root, task=meta["task"]["name"], task_config=config,
                              method=method, mask=None, seed=seed, state_names=meta["state_names"],
                              action_names=meta["action_names"], modes=modes, sigma_history=[],
                              episodes=meta["episodes"], evaluations=found))
    return runs


def _training_seed(evaluations: dict[str, dict]) -> int | None:
    """The one training seed its evaluations name (``training_seeds``), or None: a run of
    ``dipa run`` trains, collects and tests with its seed; a dataset trained with several seeds
    is no one seed's run."""
    seeds = {seed for m in evaluations.values() for seed in m.get("training_seeds") or []}
    return next(iter(seeds)) if len(seeds) == 1 and type(next(iter(seeds))) is int else None


def _checked_numbers(record, path: Path) -> dict:
    if not (isinstance(record, dict) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                             for v in record.values())):
        raise DipaError(f"{path} is not a table of seconds; move it aside")
    return record


def load_results(path: Path) -> tuple[list[RunResult], dict]:
    """The runs under an experiment folder (or the one dataset ``path``) and the experiment's
    recorded configuration and timing."""
    from dipa_cli.dataset import paths

    path = Path(path)
    if not path.exists():
        raise DipaError(f"{path} does not exist")
    if (path / "meta" / "dipa.json").exists():
        return load_runs(path), {}
    runs = [run for p in sorted(path.glob("*/meta/dipa.json")) for run in load_runs(p.parent.parent)]
    if not runs:
        raise DipaError(f"{path} holds no dipa datasets")
    info = {}
    for name in (EXPERIMENT_FILE, EXPERIMENT_TIMING, PROTOCOL_FILE):
        if (path / name).exists():
            info[name.removesuffix(".json")] = paths.read_json(path / name)
    planned: dict[str, int] = {}
    invocations = info.get("experiment", {}).get("invocations") if isinstance(info.get("experiment"), dict) else None
    for invocation in invocations if isinstance(invocations, list) else []:
        if isinstance(invocation, dict) and isinstance(invocation.get("iterations"), int):
            for name in invocation.get("runs", []) if isinstance(invocation.get("runs"), list) else []:
                planned[name] = max(planned.get(name, 0), invocation["iterations"])
    for run in runs:
        run.planned_iterations = planned.get(run.name.split(" (")[0])
    return runs, info


def load_rollouts(run: RunResult, evaluation: str):
    """The stored test rollouts of one evaluation as a pyarrow table."""
    from dipa_cli.dataset.io_utils import read_parquet

    path = rollouts_path(run.root, evaluation)
    return read_parquet(path) if path.exists() else None
