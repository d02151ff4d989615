"""Load what the commands stored — datasets' metadata, evaluations, rollouts — into plain
records for tables and figures. Reads JSON and parquet only (no torch, no simulator)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dipa_cli.errors import DipaError
from dipa_cli.methods import METHODS, canonical_sigma_mask


VARIANT_KEYS = ("n_objects", "threshold", "pace")
"""Task options that make runs different cells (absent ones are None)."""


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

    @property
    def label(self) -> str:
        return self.method + (f" ({self.mask})" if self.mask and self.mask != default_mask(self.method) else "")

    def variant(self, keys=VARIANT_KEYS) -> tuple:
        return tuple(self.task_config.get(k) for k in keys)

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

    def sigma_trace(self) -> dict[int, tuple[float, float, float]]:
        """Iteration k → (trace Σ_k, share of it from wrong mode predictions, share of it from
        timing slips); a share is NaN where not recorded (timing slips: before they were)."""
        out = {}
        for entry in self.sigma_history:
            trace = _trace(entry["sigma"])
            shares = []
            for key in ("mode_error_part", "timing_slip_part"):
                part = entry["provenance"].get(key)
                shares.append(_trace(part) / trace if part is not None and trace > 0 else float("nan"))
            out[int(entry["iteration"])] = (trace, *shares)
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


def _trace(a) -> float:
    a = np.asarray(a, np.float64)
    return float(np.trace(a) if a.ndim == 2 else a.sum())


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
    masks = {canonical_sigma_mask(e["provenance"].get("mask")) for e in meta["sigma_history"]
             if e["provenance"].get("source") == "estimate"}
    seed = None
    if "seed-" in root.name:
        try:
            seed = int(root.name.rsplit("seed-", 1)[1])
        except ValueError:
            seed = None
    evaluations = {}
    for metrics in sorted((root / "dipa" / "evaluations").glob("*/metrics.json")):
        evaluations[metrics.parent.name] = _checked_metrics(paths.read_json(metrics), metrics)
    timing_path = root / "dipa" / "timing.json"
    timing = _checked_numbers(paths.read_json(timing_path), timing_path) if timing_path.exists() else {}
    lerobot: dict[str, dict[str, dict]] = {}
    for name in [n for n, m in evaluations.items() if "lerobot_policy" in m]:
        metrics = evaluations.pop(name)
        lerobot.setdefault(str(metrics.get("method")), {})[name] = metrics
    runs = [RunResult(name=root.name, root=root, task=meta["task"]["name"], task_config=meta["task"]["config"],
                      method=meta["method"] or "-", mask=next(iter(masks)) if len(masks) == 1 else None, seed=seed,
                      state_names=meta["state_names"], action_names=meta["action_names"], modes=meta["modes"],
                      sigma_history=meta["sigma_history"], episodes=meta["episodes"], evaluations=evaluations,
                      workload=meta.get("workload", []), timing=timing)]
    for method, found in sorted(lerobot.items()):
        first = next(iter(found.values()))
        config, modes = first.get("task_config"), first.get("modes")
        if not (isinstance(config, dict) and isinstance(modes, list)
                and all(isinstance(m, dict) and isinstance(m.get("name"), str) for m in modes)):
            raise DipaError(f"{root}/dipa/evaluations/{next(iter(found))}/metrics.json lacks the task configuration "
                            f"or the mode table of a LeRobot policy's evaluation; run `dipa evaluate` again")
        runs.append(RunResult(name=f"{root.name} ({method})", root=root, task=meta["task"]["name"], task_config=config,
                              method=method, mask=None, seed=seed, state_names=meta["state_names"],
                              action_names=meta["action_names"], modes=modes, sigma_history=[],
                              episodes=meta["episodes"], evaluations=found))
    return runs


_METRIC_FIELDS = {"iteration": int, "success_rate": (int, float), "episodes": int, "per_episode": list}


def _checked_metrics(metrics, path: Path) -> dict:
    problems = [] if isinstance(metrics, dict) else ["not a table"]
    if not problems:
        problems = [f"{key} is missing or not {getattr(kind, '__name__', 'a number')}"
                    for key, kind in _METRIC_FIELDS.items()
                    if not isinstance(metrics.get(key), kind) or isinstance(metrics.get(key), bool)]
    if not problems and not all(isinstance(e, dict) and isinstance(e.get("success"), bool)
                                for e in metrics["per_episode"]):
        problems = ["per_episode entries lack a success flag"]
    if problems:
        raise DipaError(f"{path} is not an evaluation's metrics ({problems[0]}); move it aside or run "
                        f"`dipa evaluate` again")
    return metrics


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
    for name in ("experiment.json", "timing.json"):
        if (path / name).exists():
            info[name.removesuffix(".json")] = paths.read_json(path / name)
    return runs, info


def load_rollouts(run: RunResult, evaluation: str):
    """The stored test rollouts of one evaluation as a pyarrow table."""
    from dipa_cli.dataset.io_utils import read_parquet

    path = run.root / "dipa" / "evaluations" / evaluation / "rollouts.parquet"
    return read_parquet(path) if path.exists() else None
