"""``train_iteration`` and ``update_disturbance_iteration``: Alg. 1's learning steps, reading
episodes from a dipa dataset and storing checkpoints and Σ with it, so the folder can move to
another machine and the loop continue there.

    dipa train --dataset datasets/pick_place-dipa-n1 --iter 1
    dipa update-disturbance --dataset datasets/pick_place-dipa-n1 --iter 1
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from dipa_cli.dataset import DipaDataset
from dipa_cli.errors import DipaError
from dipa_cli.methods import Method, get_method
from dipa_cli.rollout.evaluate import policies_dir, trained_systems


@dataclass
class TrainIterationConfig:
    dataset: Path
    """Dataset folder; checkpoints go to ``<dataset>/dipa/policies/iter-<k>/seed-<s>/``."""
    iteration: int
    """Train on all episodes of iterations 1..k."""
    seeds: int = 3
    """Number of training seeds."""
    first_seed: int = 0
    """Seeds are first_seed, first_seed + 1, ..."""
    method: str | None = None
    """Method; default: the one the dataset was collected for."""
    train: dict = field(default_factory=dict)
    """``TrainConfig`` fields (epochs, hidden, batch_size, lr, patience, val_fraction, device)."""

    def __post_init__(self):
        if self.seeds < 1:
            raise DipaError(f"--seeds must be ≥ 1, got {self.seeds}")


def dataset_task_and_method(ds: DipaDataset, method_name: str | None) -> tuple[object, Method]:
    """The dataset's task (rebuilt from its stored configuration) and method."""
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import load_task

    name = method_name or ds.method
    if name is None:
        raise DipaError(f"{ds.root} records no method; pass --method")
    if method_name and ds.method and method_name != ds.method:
        raise DipaError(f"{ds.root} was collected for {ds.method}, not {method_name}")
    try:
        method = get_method(name)
        task = load_task(ds.task_name, **ds.task_config)
    except TaskConfigError as err:
        raise DipaError(str(err)) from None
    return task, method


def _check_iteration(ds: DipaDataset, k: int) -> None:
    if k not in ds.iterations:
        have = ", ".join(map(str, ds.iterations)) or "none"
        raise DipaError(f"{ds.root} has no episodes of iteration {k} (iterations: {have})")


def train_iteration(config: TrainIterationConfig, progress: Callable[[object], None] | None = None) -> list:
    """Train one system per seed on iterations 1..k; returns the ``TrainResult``s."""
    from dipa_cli.learning.train import TrainConfig, train_system

    with DipaDataset.open(config.dataset, write=True) as ds:  # the lock keeps two trainings apart
        _check_iteration(ds, config.iteration)
        task, method = dataset_task_and_method(ds, config.method)
        episodes = ds.episodes(range(1, config.iteration + 1))
        results = []
        for seed in range(config.first_seed, config.first_seed + config.seeds):
            out = policies_dir(config.dataset, config.iteration) / f"seed-{seed}"
            result = train_system(episodes, task, method, TrainConfig(seed=seed, **config.train), out)
            results.append(result)
            if progress:
                progress(result)
        ds.record_artifacts(policies_dir(config.dataset, config.iteration))
        return results


def checkpoint_id(system_dir: Path) -> str:
    """sha256 of a checkpoint's ``system.json`` (which itself holds every network's sha256)."""
    return hashlib.sha256((Path(system_dir) / "system.json").read_bytes()).hexdigest()


@dataclass
class DisturbanceConfig:
    dataset: Path
    iteration: int
    """Use the iteration-k policies on the iteration-k data; writes Σ_{k+1}."""
    mask: str | None = None
    """Σ mask (``methods.SIGMA_MASKS``); default: the method's."""
    full_covariance: bool = False
    """Estimate a full covariance instead of per-dimension variances."""
    held_out: bool = False
    """Cross-fit by episode instead of the paper's in-sample estimate (trains fold models)."""
    folds: int = 5
    constrained: bool = True
    """Mode decoding on recorded data bound to the cycle (from the previous demonstrated mode)."""
    method: str | None = None


def update_disturbance_iteration(config: DisturbanceConfig):
    """Estimate Σ_{k+1}, record it in the dataset's Σ history with provenance; return it."""
    from dipa_cli.learning.crossfit import crossfit_sigma
    from dipa_cli.learning.disturbance import update_disturbance
    from dipa_cli.learning.system import LearnedSystem
    from dipa_cli.learning.train import TrainConfig

    with DipaDataset.open(config.dataset, write=True) as ds:
        _check_iteration(ds, config.iteration)
        task, method = dataset_task_and_method(ds, config.method)
        if not method.disturbance:
            raise DipaError(f"method {method.name} injects no disturbance; Σ stays 0 (collect the next "
                            f"iteration directly)")
        dirs = trained_systems(config.dataset, config.iteration)
        systems = [LearnedSystem.load(d) for d in dirs]
        if config.held_out:
            train_cfg = systems[0].meta["training"]["config"]
            train_cfg = {k: (tuple(v) if k == "hidden" else v) for k, v in train_cfg.items()}
            estimate = crossfit_sigma(ds.episodes(range(1, config.iteration + 1)), task, method,
                                      TrainConfig(**train_cfg), policies_dir(config.dataset, config.iteration) / "crossfit",
                                      seeds=[s.seed for s in systems], folds=config.folds,
                                      score_iteration=config.iteration, mask=config.mask,
                                      full_covariance=config.full_covariance, constrained=config.constrained)
            ds.record_artifacts(policies_dir(config.dataset, config.iteration) / "crossfit")
        else:
            estimate = update_disturbance(systems, ds.episodes([config.iteration]), task, method,
                                          mask=config.mask, full_covariance=config.full_covariance,
                                          constrained=config.constrained)
        root = Path(config.dataset)
        provenance = {
            "source": "estimate", "method": method.name, "mask": estimate.mask,
            "estimate": "held-out" if config.held_out else "in-sample",
            "policies": [{"path": str(d.relative_to(root)), "sha256": checkpoint_id(d), "seed": s.seed}
                         for d, s in zip(dirs, systems)],
            "steps": int(estimate.steps), "mode_error_steps": int(estimate.mode_error_steps),
            "action_error_part": np.asarray(estimate.action_error_part).tolist(),
            "mode_error_part": np.asarray(estimate.mode_error_part).tolist(),
            "targets": estimate.targets,
            "timing_slip_part": (None if estimate.timing_slip_part is None
                                 else np.asarray(estimate.timing_slip_part).tolist()),
            "timing_slip_steps": int(estimate.timing_slip_steps),
            "wrong_mode_distances": estimate.wrong_mode_distances,
            "constrained_modes": config.constrained,
            "estimator": {k: v for k, v in estimate.provenance.items() if k != "episodes"},
        }
        ds.set_sigma(config.iteration + 1, estimate.sigma, full_covariance=config.full_covariance,
                     provenance=provenance)
        return estimate
