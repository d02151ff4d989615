"""A held-out Σ estimate: cross-fitted by episode.

The paper's Σ is in-sample (the policies are scored on data they were trained on) and so
understates the errors a learned system makes on states it has not seen. Here the scored
episodes (those of ``score_iteration``) are cut into folds; each fold is scored by systems
trained on every other episode, so each step's â comes from a system that never saw it.

Fold systems are written to ``out_dir/seed{s}/fold{f}/``; the provenance names them relative to
``out_dir`` (which may be a staging folder renamed afterwards).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DipaError
from dipa_cli.learning.disturbance import (
    POOLING,
    ManualActionQueries,
    SigmaEstimate,
    check_system_fits,
    pooled_sigma,
    resolve_sigma_mask,
    sigma_diagnostics,
    sigma_inputs,
)
from dipa_cli.learning.system import LearnedSystem, episode_ids
from dipa_cli.learning.train import TrainConfig, train_system
from dipa_cli.methods import DEFAULT_OR_DECODING, Method, check_or_decoding
from dipa_cli.tasks.base import Task


@dataclass
class FoldSystems:
    """The fold systems of a cross-fit: per seed, each fold's system and the positions (in
    ``episodes``) of the episodes it scores."""

    episodes: Sequence[Episode]
    score_iteration: int
    fold_positions: list[list[int]]
    fold_seed: int
    seeds: tuple[int, ...]
    systems: list[list[LearnedSystem]]
    """``systems[seed index][fold]``."""
    checkpoints: list[dict]


def train_fold_systems(episodes: Sequence[Episode], task: Task, method: Method, config: TrainConfig,
                       out_dir: Path, *, seeds: Sequence[int] | None = None, folds: int = 5,
                       score_iteration: int | None = None, fold_seed: int = 0) -> FoldSystems:
    """The episodes of ``score_iteration`` (default: the latest) cut into folds, and for each
    fold and seed (default: ``config.seed``) a system trained on all other ``episodes`` (all
    iterations), written to ``out_dir/seed{s}/fold{f}/``."""
    seeds = (config.seed,) if seeds is None else tuple(seeds)
    if not seeds:
        raise DipaError("no seeds to train fold systems with")
    if score_iteration is None:
        score_iteration = max(int(ep.iteration) for ep in episodes)
    scored = [i for i, ep in enumerate(episodes) if ep.iteration == score_iteration]
    k = min(folds, len(scored))
    if k < 2:
        raise DipaError(f"cross-fitting needs at least 2 episodes of iteration {score_iteration} "
                        f"and folds ≥ 2; have {len(scored)} episode(s), folds={folds}")
    order = np.random.default_rng(fold_seed).permutation(scored)
    fold_positions = [sorted(order[f::k].tolist()) for f in range(k)]

    out_dir = Path(out_dir)
    systems, checkpoints = [], []
    for seed in seeds:
        per_fold = []
        for f, held_out in enumerate(fold_positions):
            run_dir = out_dir / f"seed{seed}" / f"fold{f}"
            held = set(held_out)
            kept = [ep for i, ep in enumerate(episodes) if i not in held]
            train_system(kept, task, method, replace(config, seed=seed), run_dir)
            system = LearnedSystem.load(run_dir)
            check_system_fits(system, task, method)
            per_fold.append(system)
            checkpoints.append({"dir": run_dir.relative_to(out_dir).as_posix(), "seed": seed, "fold": f,
                                "sha256": system.checkpoint_sha256})
        systems.append(per_fold)
    return FoldSystems(episodes=episodes, score_iteration=score_iteration, fold_positions=fold_positions,
                       fold_seed=fold_seed, seeds=seeds, systems=systems, checkpoints=checkpoints)


def crossfit_estimate(fitted: FoldSystems, task: Task, method: Method, *, mask: str | None = None,
                      full_covariance: bool = False, decoding: str = DEFAULT_OR_DECODING) -> SigmaEstimate:
    """Σ with every held-out episode scored by its fold's system, pooled as ``update_disturbance``
    pools seeds, with the same estimator (the mask, o^R decoded by ``decoding``, the operators
    answering the manual-action queries)."""
    mask = resolve_sigma_mask(method, mask)
    check_or_decoding(decoding)
    queries = ManualActionQueries(task)
    episodes = fitted.episodes
    inputs = []
    for per_fold in fitted.systems:
        scored = [sigma_inputs(system, [episodes[i] for i in held_out], task, method, decoding=decoding,
                               queries=queries)
                  for system, held_out in zip(per_fold, fitted.fold_positions)]
        inputs.append({key: np.concatenate([p[key] for p in scored]) for key in scored[0]})

    estimate, per_seed = pooled_sigma(inputs, manual_modes=task.manual_modes, mask=mask,
                                      uses_mode_policy=method.sigma_uses_mode_policy,
                                      full_covariance=full_covariance)
    ids = episode_ids(episodes)
    estimate.provenance = {
        "method": method.name,
        "estimate": "cross-fitted by episode",
        "or_decoding": decoding,
        "constrained_modes": decoding != "free",
        "pooling": POOLING,
        "score_iteration": fitted.score_iteration,
        "folds": [[ids[i] for i in fold] for fold in fitted.fold_positions],
        "fold_seed": fitted.fold_seed,
        "episodes": [ids[i] for i, ep in enumerate(episodes) if ep.iteration == fitted.score_iteration],
        "seeds": list(fitted.seeds),
        "checkpoints": fitted.checkpoints,
        **sigma_diagnostics(estimate, inputs, task, method, queries),
        "per_seed": [e.to_dict() for e in per_seed],
    }
    return estimate


def crossfit_sigma(episodes: Sequence[Episode], task: Task, method: Method, config: TrainConfig,
                   out_dir: Path, *, seeds: Sequence[int] | None = None, folds: int = 5,
                   score_iteration: int | None = None, fold_seed: int = 0,
                   mask: str | None = None, full_covariance: bool = False,
                   decoding: str = DEFAULT_OR_DECODING) -> SigmaEstimate:
    """Σ scored on the episodes of ``score_iteration`` by fold systems trained on all other
    episodes (``train_fold_systems``, then ``crossfit_estimate``)."""
    resolve_sigma_mask(method, mask)
    check_or_decoding(decoding)
    fitted = train_fold_systems(episodes, task, method, config, out_dir, seeds=seeds, folds=folds,
                                score_iteration=score_iteration, fold_seed=fold_seed)
    return crossfit_estimate(fitted, task, method, mask=mask, full_covariance=full_covariance, decoding=decoding)
