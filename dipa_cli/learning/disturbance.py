"""The Σ update of Alg. 1 (Eq. semi-automatic_disturbance_update_analytical_solution); numpy only.

    Σ_{k+1} = mean over t ∈ S of (â_t − a*_t)²      (per action dimension; or mean outer product)

``a*_t`` is the operator's clean action recorded at step t; ``â_t`` is what the learned system
would do at ``s_t``. The methods differ only in ``S`` (the mask) and ``â`` (with or without the
mode policy):

- DIPA: ``â_t = π(s_t)`` if the predicted mode ``o^R_t`` is manual, else ``π_auto(o^R_t)``;
  ``S`` = steps where ``o^R_t`` or the demonstrated ``o*_t`` is manual (``union``).
- DIPA(-), S-DIPA(-): ``â_t = π(s_t)`` (S-DIPA(-): the network of mode ``o*_t``), ``S`` = steps
  where ``o*_t`` is manual (``demonstrated``).
- DART: ``â_t = π(s_t)``, ``S`` = every step (``all``).
``predicted`` (``o^R_t`` manual only) is the paper's equation taken literally.

The estimate is split into the steps where the predicted mode equals the demonstrated one
(``action_error_part``) and those where it does not (``mode_error_part``); both are divided by
the same |S|, so they sum to Σ.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DipaError
from dipa_cli.learning.system import LearnedSystem, choose_modes, episode_ids
from dipa_cli.methods import SIGMA_MASKS, Method
from dipa_cli.tasks.base import Task

POOLING = ("(seed, step) pairs pooled: Σ = Σ_seeds Σ_{t∈S_seed} e_t² / Σ_seeds |S_seed|, "
           "the maximum-likelihood variance of all seeds' errors together")


@dataclass
class SigmaEstimate:
    sigma: np.ndarray
    """(A,) variances, or (A, A) covariance with ``full_covariance``."""
    action_error_part: np.ndarray
    """Contribution of steps in S whose predicted mode equals the demonstrated one."""
    mode_error_part: np.ndarray
    """Contribution of steps in S whose predicted mode differs from the demonstrated one."""
    steps: int
    """|S|, the number of (seed, step) pairs averaged over."""
    mode_error_steps: int
    mask: str
    full_covariance: bool
    uses_mode_policy: bool
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"sigma": self.sigma.tolist(), "action_error_part": self.action_error_part.tolist(),
                "mode_error_part": self.mode_error_part.tolist(), "steps": self.steps,
                "mode_error_steps": self.mode_error_steps, "mask": self.mask,
                "full_covariance": self.full_covariance, "uses_mode_policy": self.uses_mode_policy,
                "provenance": self.provenance}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SigmaEstimate":
        arrays = {k: np.asarray(d[k], np.float64)
                  for k in ("sigma", "action_error_part", "mode_error_part")}
        return cls(**arrays, steps=int(d["steps"]), mode_error_steps=int(d["mode_error_steps"]),
                   mask=d["mask"], full_covariance=bool(d["full_covariance"]),
                   uses_mode_policy=bool(d["uses_mode_policy"]),
                   provenance=dict(d.get("provenance", {})))


def predicted_modes_on_data(mode_probs: np.ndarray, demo_mode: np.ndarray,
                            cycle: Sequence[int], constrained: bool = True) -> np.ndarray:
    """The learned system's mode at each step of one recorded episode.

    "Current" is the demonstrated mode of the previous step (``cycle[0]`` at the first), so a
    constrained prediction is either that mode or the next one of the cycle.
    """
    demo_mode = np.asarray(demo_mode, np.int64)
    current = np.concatenate([[cycle[0]], demo_mode[:-1]]).astype(np.int64)
    return choose_modes(mode_probs, current, tuple(cycle), constrained)


def estimate_sigma(*, demo_mode: np.ndarray, clean_action: np.ndarray,
                   predicted_mode: np.ndarray, policy_action: np.ndarray,
                   auto_action_at_predicted: np.ndarray | None = None,
                   manual_modes: Sequence[int], mask: str, uses_mode_policy: bool,
                   full_covariance: bool = False) -> SigmaEstimate:
    """Σ from per-step arrays (T,) / (T, A). ``policy_action`` is the action policy's output at
    each step; ``auto_action_at_predicted`` (needed with ``uses_mode_policy``) the automatic
    action of the predicted mode."""
    if mask not in SIGMA_MASKS:
        raise DipaError(f"unknown Σ mask {mask!r}; choose from {', '.join(SIGMA_MASKS)}")
    demo_mode = np.asarray(demo_mode, np.int64)
    predicted_mode = np.asarray(predicted_mode, np.int64)
    clean_action = np.asarray(clean_action, np.float64)
    estimate = np.asarray(policy_action, np.float64)
    predicted_manual = np.isin(predicted_mode, manual_modes)
    demo_manual = np.isin(demo_mode, manual_modes)
    if uses_mode_policy:
        if auto_action_at_predicted is None:
            raise ValueError("uses_mode_policy needs auto_action_at_predicted")
        estimate = np.where(predicted_manual[:, None], estimate,
                            np.asarray(auto_action_at_predicted, np.float64))
    in_s = {"union": predicted_manual | demo_manual, "predicted": predicted_manual,
            "demonstrated": demo_manual, "all": np.ones(len(demo_mode), bool)}[mask]
    steps = int(in_s.sum())
    if steps == 0:
        raise DipaError(f"no steps in the Σ mask {mask!r}: Σ is undefined")
    error = (estimate - clean_action)[in_s]
    wrong_mode = (predicted_mode != demo_mode)[in_s]
    if full_covariance:
        products = error[:, :, None] * error[:, None, :]
    else:
        products = error ** 2
    mode_part = products[wrong_mode].sum(axis=0) / steps
    action_part = products[~wrong_mode].sum(axis=0) / steps
    return SigmaEstimate(sigma=action_part + mode_part, action_error_part=action_part,
                         mode_error_part=mode_part, steps=steps,
                         mode_error_steps=int(wrong_mode.sum()), mask=mask,
                         full_covariance=full_covariance, uses_mode_policy=uses_mode_policy)


# The learned systems on recorded episodes --------------------------------------------------

def resolve_sigma_mask(method: Method, mask: str | None) -> str:
    """The mask a Σ update of ``method`` uses: ``mask`` if given, else the method's own."""
    if not method.disturbance:
        raise DipaError(f"method {method.name!r} injects no disturbance; it has no Σ to update")
    try:
        return method.with_mask(mask).sigma_mask
    except ValueError as e:
        raise DipaError(str(e)) from None


def check_system_fits(system: LearnedSystem, task: Task, method: Method) -> None:
    problems = []
    if system.method != method.name:
        problems.append(f"trained for method {system.method!r}, not {method.name!r}")
    if system.task_name != task.name or system.modes != task.modes:
        problems.append(f"trained on task {system.task_name!r} with modes "
                        f"{[m.name for m in system.modes]}, not {task.name!r} with "
                        f"{[m.name for m in task.modes]}")
    if (system.state_names != list(task.state_names)
            or system.action_names != list(task.action_names)):
        problems.append("its state/action names differ from the task's")
    if problems:
        raise DipaError(f"{system.directory}: " + "; ".join(problems))


def sigma_inputs(system: LearnedSystem, episodes: Sequence[Episode], task: Task, method: Method,
                 *, constrained: bool) -> dict[str, np.ndarray]:
    """The per-step arrays ``estimate_sigma`` needs, for one system on recorded episodes."""
    uses_mode_policy = method.sigma_uses_mode_policy
    parts = []
    for ep in episodes:
        if system.partial_automation:
            predicted = predicted_modes_on_data(system.mode_probs(ep.state), ep.mode,
                                                system.cycle, constrained)
        else:
            predicted = ep.mode
        parts.append({
            "demo_mode": ep.mode,
            "clean_action": ep.action,
            "predicted_mode": predicted,
            "policy_action": system.manual_actions(
                ep.state, _network_modes(predicted, ep.mode, task.manual_modes, uses_mode_policy)),
            **({"auto_action_at_predicted": task.auto_actions(predicted, ep.state)}
               if uses_mode_policy else {}),
        })
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _network_modes(predicted: np.ndarray, demo: np.ndarray, manual_modes: Sequence[int],
                   uses_mode_policy: bool) -> np.ndarray:
    """Which manual mode's action network gives ``π(s_t)`` (matters only with one network per
    manual mode): the predicted mode for DIPA, the demonstrated one otherwise, the other one
    when that is automatic. A step where both are automatic enters â only under the ``all``
    mask without the mode policy; it takes the first manual mode's network."""
    primary, secondary = (predicted, demo) if uses_mode_policy else (demo, predicted)
    return np.where(np.isin(primary, manual_modes), primary,
                    np.where(np.isin(secondary, manual_modes), secondary, manual_modes[0]))


def pooled_sigma(inputs: list[dict[str, np.ndarray]], *, manual_modes: Sequence[int], mask: str,
                 uses_mode_policy: bool,
                 full_covariance: bool) -> tuple[SigmaEstimate, list[SigmaEstimate]]:
    """The estimate over all seeds' (seed, step) pairs (see ``POOLING``), and each seed's."""
    common = dict(manual_modes=manual_modes, mask=mask, uses_mode_policy=uses_mode_policy,
                  full_covariance=full_covariance)
    per_seed = [estimate_sigma(**arrays, **common) for arrays in inputs]
    pooled = estimate_sigma(**{k: np.concatenate([a[k] for a in inputs]) for k in inputs[0]},
                            **common)
    return pooled, per_seed


def update_disturbance(systems: Sequence[LearnedSystem], episodes: Sequence[Episode], task: Task,
                       method: Method, *, mask: str | None = None, full_covariance: bool = False,
                       constrained: bool = True) -> SigmaEstimate:
    """Σ_{k+1} from the trained systems (one per seed) run on the recorded iteration-k
    episodes: the paper's in-sample estimate, pooled over seeds (``POOLING``)."""
    mask = resolve_sigma_mask(method, mask)
    if not systems:
        raise DipaError("no trained systems to estimate Σ with")
    if not episodes:
        raise DipaError("no episodes to estimate Σ on")
    for system in systems:
        check_system_fits(system, task, method)
    inputs = [sigma_inputs(s, episodes, task, method, constrained=constrained) for s in systems]
    estimate, per_seed = pooled_sigma(inputs, manual_modes=task.manual_modes, mask=mask,
                                      uses_mode_policy=method.sigma_uses_mode_policy,
                                      full_covariance=full_covariance)
    estimate.provenance = {
        "method": method.name,
        "estimate": "in-sample",
        "constrained_modes": constrained,
        "pooling": POOLING,
        "episodes": episode_ids(episodes),
        "iterations": sorted({int(ep.iteration) for ep in episodes}),
        "seeds": [s.seed for s in systems],
        "checkpoints": [{"dir": str(s.directory), "seed": s.seed, "sha256": s.checkpoint_sha256}
                        for s in systems],
        "per_seed": [e.to_dict() for e in per_seed],
    }
    return estimate
