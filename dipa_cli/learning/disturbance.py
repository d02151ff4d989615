"""The Σ update of Alg. 1 (Eq. semi-automatic_disturbance_update_analytical_solution); numpy only.

    Σ_{k+1} = mean over t ∈ S of (â_t − target_t)²      (per action dimension; or mean outer product)

``â_t`` is what the learned system would do at ``s_t``, ``o^R_t`` the mode its mode policy
predicts there, ``o*_t`` the demonstrated mode. The Σ masks (``methods.SIGMA_MASKS``) say which
steps form S and what ``â_t`` is compared with:

- ``predicted-manual`` (DIPA; the paper's Eq. objective_semi-automatic_disturbance_update_with_
  delta_function): S = steps where ``o^R_t`` is manual, δ(o^R_t = C); ``â_t = π(s_t)`` from the
  network serving ``o^R_t``; the target is the operator's manual action in ``o^R_t`` at ``s_t``:
  the recorded clean action where the operator was in that mode (``o*_t = o^R_t``), otherwise its
  answer to "what would you do by hand in mode o^R_t here" (``Operator.manual_action``). No
  automatic action enters: a wrong automatic prediction on a manual step leaves the step out of
  S, a wrong manual prediction on an automatic step adds the manual policy's deviation from the
  operator's manual action. Where the operator cannot answer, ``FALLBACK``.
- ``predicted-recorded``: the same S against the recorded clean action, which on a step the
  operator ran automatically is the automatic action.
- ``union-recorded``: S = steps where ``o^R_t`` or ``o*_t`` is manual; ``â_t = π(s_t)`` if ``o^R_t``
  is manual, else ``π_auto(o^R_t)`` (with the mode policy); against the recorded clean action.
- ``demonstrated`` (DIPA(-), S-DIPA(-)): S = steps where ``o*_t`` is manual, ``â_t = π(s_t)``
  (S-DIPA(-): the network of ``o*_t``), against the recorded clean action.
- ``all`` (DART): every step, against the recorded clean action.

The estimate is split into the steps of S whose predicted mode equals the demonstrated one
(``action_error_part``) and those where it does not (``mode_error_part``); both are divided by
the same |S|, so they sum to Σ. Within the mode-error part, ``timing_slip_part`` is the share of
timing slips: a wrong mode one step before or after a demonstrated switch, where the learned
switch comes one step early or late (``switch_diagnostics``) — not the fatal mode error of a
switch far from where the operator switches.

``o^R_t`` on a recorded episode is decoded one of three ways (``methods.OR_DECODINGS``,
``predicted_modes_on_data``): bound to the cycle from the demonstrated previous mode (the
default), bound to it from the mode policy's own previous prediction (errors persist, as when
the learned system drives), or the free arg-max of φ(s_t). Every estimate records its wrong-mode
steps split into timing slips, other steps next to a switch and steps away from any switch
(``wrong_modes``), and, for DIPA, DIPA(-)'s Σ on the same systems and steps.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DipaError
from dipa_cli.learning.system import LearnedSystem, choose_modes, episode_ids
from dipa_cli.methods import DEFAULT_OR_DECODING, Method, check_or_decoding, check_sigma_mask
from dipa_cli.tasks.base import Task

POOLING = ("(seed, step) pairs pooled: Σ = Σ_seeds Σ_{t∈S_seed} e_t² / Σ_seeds |S_seed|, "
           "the maximum-likelihood variance of all seeds' errors together")
FALLBACK = ("dropped: a step whose predicted manual mode the operator was not in, and whose operator cannot "
            "say what it would do by hand there, is left out of S")
"""What ``predicted-manual`` does where the operator cannot answer the manual-action query (a
person, a replay, imported data). Dropping keeps every target a manual action, as in the paper's
equation; the alternative, the recorded clean action, would be the automatic action there (with
the cycle-bound decoding a wrongly predicted manual mode is always next to an automatic one),
which is what the ``*-recorded`` masks measure. Without answers Σ is then the action policy's
error on the correctly predicted manual steps; ``targets["fallback"]`` counts what was dropped."""
RECORDED_VARIANTS = ("predicted-manual", "predicted-recorded", "union-recorded")
"""The masks whose Σ an update of a method with the mode policy also records, for comparison."""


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
    targets: dict[str, int] = field(default_factory=dict)
    """Steps of S compared with the recorded clean action (``recorded``) and with the operator's
    answer to the manual-action query (``queried``), and steps left out of S because the operator
    could not answer (``fallback``, see ``FALLBACK``)."""
    timing_slip_part: np.ndarray | None = None
    """The part of ``mode_error_part`` from timing slips; None when switches were not given."""
    timing_slip_steps: int = 0
    wrong_mode_distances: dict[str, dict[str, int]] = field(default_factory=dict)
    """Every wrong-mode step (in S or not), by whether the mode policy predicted a manual or an
    automatic mode: distance in steps to the nearest demonstrated switch → count ("none": the
    episode has no switch)."""
    wrong_modes: dict[str, int] = field(default_factory=dict)
    """Every scored step (in S or not): ``steps``, ``wrong`` (predicted ≠ demonstrated mode) and its
    split into ``timing_slips``, ``near_switch`` (other wrong steps within one step of a switch) and
    ``away_from_switch`` (more than one step from any switch, or in an episode without one); empty
    when switches were not given."""
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"sigma": self.sigma.tolist(), "action_error_part": self.action_error_part.tolist(),
                "mode_error_part": self.mode_error_part.tolist(), "steps": self.steps,
                "mode_error_steps": self.mode_error_steps, "mask": self.mask,
                "full_covariance": self.full_covariance, "uses_mode_policy": self.uses_mode_policy,
                "targets": self.targets,
                "timing_slip_part": None if self.timing_slip_part is None else self.timing_slip_part.tolist(),
                "timing_slip_steps": self.timing_slip_steps,
                "wrong_mode_distances": self.wrong_mode_distances, "wrong_modes": self.wrong_modes,
                "provenance": self.provenance}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SigmaEstimate":
        arrays = {k: np.asarray(d[k], np.float64)
                  for k in ("sigma", "action_error_part", "mode_error_part")}
        slips = d.get("timing_slip_part")
        return cls(**arrays, steps=int(d["steps"]), mode_error_steps=int(d["mode_error_steps"]),
                   mask=d["mask"], full_covariance=bool(d["full_covariance"]),
                   uses_mode_policy=bool(d["uses_mode_policy"]), targets=dict(d.get("targets", {})),
                   timing_slip_part=None if slips is None else np.asarray(slips, np.float64),
                   timing_slip_steps=int(d.get("timing_slip_steps", 0)),
                   wrong_mode_distances=dict(d.get("wrong_mode_distances", {})),
                   wrong_modes=dict(d.get("wrong_modes", {})),
                   provenance=dict(d.get("provenance", {})))

    def trace(self) -> float:
        return _trace(self.sigma)

    def share(self, part: np.ndarray | None) -> float | None:
        """trace(part) / trace(Σ); None when unknown or Σ is 0."""
        total = _trace(self.sigma)
        return None if part is None or total == 0 else _trace(part) / total


def _trace(a: np.ndarray) -> float:
    a = np.asarray(a, np.float64)
    return float(np.trace(a) if a.ndim == 2 else a.sum())


def predicted_modes_on_data(mode_probs: np.ndarray, ran_mode: np.ndarray, cycle: Sequence[int],
                            decoding: str = DEFAULT_OR_DECODING) -> np.ndarray:
    """The learned system's mode o^R_t at each step of one recorded episode (``methods.OR_DECODINGS``).

    ``demonstrated-previous``: "current" is the mode that ran at the previous step (``cycle[0]``
    at the first) — the demonstrated one, or in a takeover episode whoever's mode ran — so a
    prediction is either that mode or the next one of the cycle, as the operator's own choice
    there was. ``own-previous``: "current" is the prediction at the previous step (``cycle[0]``
    at the first), as in a rollout, so a wrong switch stays wrong until the policy advances
    again. ``free``: the arg-max over all modes.
    """
    check_or_decoding(decoding)
    cycle = tuple(cycle)
    if decoding == "free":
        return choose_modes(mode_probs, np.zeros(len(mode_probs), np.int64), cycle, constrained=False)
    if decoding == "demonstrated-previous":
        ran_mode = np.asarray(ran_mode, np.int64)
        current = np.concatenate([[cycle[0]], ran_mode[:-1]]).astype(np.int64)
        return choose_modes(mode_probs, current, cycle)
    predicted = np.empty(len(mode_probs), np.int64)
    current = np.array([cycle[0]], np.int64)
    for t in range(len(mode_probs)):
        current = choose_modes(mode_probs[t:t + 1], current, cycle)
        predicted[t] = current[0]
    return predicted


def switch_diagnostics(demo_mode: np.ndarray, predicted_mode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For one episode: each step's distance to the nearest demonstrated switch, counted so that
    the steps either side of a switch are 1 (−1 in an episode without a switch); and which steps
    are timing slips — the predicted mode is the demonstrated mode of the neighbouring step
    across a switch: ``o^R_t = o*_{t+1} ≠ o*_t`` (the learned switch one step early) or
    ``o^R_t = o*_{t−1} ≠ o*_t`` (one step late)."""
    demo = np.asarray(demo_mode, np.int64)
    predicted = np.asarray(predicted_mode, np.int64)
    t = np.arange(len(demo))
    switches = np.flatnonzero(demo[1:] != demo[:-1]) + 1  # first steps of a new mode
    if len(switches):
        after = np.searchsorted(switches, t, side="right")  # switches[after] > t >= switches[after - 1]
        ahead = np.where(after < len(switches), switches[np.minimum(after, len(switches) - 1)] - t, np.inf)
        behind = np.where(after > 0, t - switches[np.maximum(after - 1, 0)] + 1, np.inf)
        distance = np.minimum(ahead, behind).astype(np.int64)
    else:
        distance = np.full(len(demo), -1, np.int64)
    changes = demo[1:] != demo[:-1]
    slip = np.zeros(len(demo), bool)
    slip[:-1] |= changes & (predicted[:-1] == demo[1:])
    slip[1:] |= changes & (predicted[1:] == demo[:-1])
    return distance, slip


def _histogram(distances: np.ndarray) -> dict[str, int]:
    counts = Counter(int(d) for d in distances)
    return {("none" if d < 0 else str(d)): n for d, n in sorted(counts.items())}


def estimate_sigma(*, demo_mode: np.ndarray, clean_action: np.ndarray,
                   predicted_mode: np.ndarray, policy_action: np.ndarray,
                   auto_action_at_predicted: np.ndarray | None = None,
                   queried_action: np.ndarray | None = None,
                   switch_distance: np.ndarray | None = None, timing_slip: np.ndarray | None = None,
                   manual_modes: Sequence[int], mask: str, uses_mode_policy: bool,
                   full_covariance: bool = False) -> SigmaEstimate:
    """Σ from per-step arrays (T,) / (T, A). ``policy_action`` is the action policy's output at
    each step; ``auto_action_at_predicted`` (needed with ``uses_mode_policy`` under the
    ``*-recorded``, ``demonstrated`` and ``all`` masks) the automatic action of the predicted
    mode; ``queried_action`` (needed with ``predicted-manual``) the operator's manual action in
    the predicted mode, NaN where it was not asked or could not answer; ``switch_distance`` and
    ``timing_slip`` (optional) from ``switch_diagnostics``."""
    check_sigma_mask(mask)
    demo_mode = np.asarray(demo_mode, np.int64)
    predicted_mode = np.asarray(predicted_mode, np.int64)
    clean_action = np.asarray(clean_action, np.float64)
    estimate = np.asarray(policy_action, np.float64)
    predicted_manual = np.isin(predicted_mode, manual_modes)
    demo_manual = np.isin(demo_mode, manual_modes)
    wrong = predicted_mode != demo_mode
    if mask == "predicted-manual":
        if queried_action is None:
            raise ValueError("the predicted-manual mask needs queried_action")
        queried = np.asarray(queried_action, np.float64)
        asked = predicted_manual & wrong
        answered = asked & ~np.isnan(queried).any(axis=1)
        in_s = predicted_manual & (~wrong | answered)
        target = np.where(wrong[:, None], queried, clean_action)
        targets = {"recorded": int((predicted_manual & ~wrong).sum()), "queried": int(answered.sum()),
                   "fallback": int((asked & ~answered).sum())}
    else:
        if uses_mode_policy:
            if auto_action_at_predicted is None:
                raise ValueError("uses_mode_policy needs auto_action_at_predicted")
            estimate = np.where(predicted_manual[:, None], estimate,
                                np.asarray(auto_action_at_predicted, np.float64))
        in_s = {"union-recorded": predicted_manual | demo_manual, "predicted-recorded": predicted_manual,
                "demonstrated": demo_manual, "all": np.ones(len(demo_mode), bool)}[mask]
        target = clean_action
        targets = {"recorded": int(in_s.sum()), "queried": 0, "fallback": 0}
    steps = int(in_s.sum())
    if steps == 0:
        raise DipaError(f"no steps in the Σ mask {mask!r}: Σ is undefined")
    error = (estimate - target)[in_s]
    wrong_in_s = wrong[in_s]
    products = error[:, :, None] * error[:, None, :] if full_covariance else error ** 2
    mode_part = products[wrong_in_s].sum(axis=0) / steps
    action_part = products[~wrong_in_s].sum(axis=0) / steps
    slip_part, slip_steps = None, 0
    if timing_slip is not None:
        slips_in_s = np.asarray(timing_slip, bool)[in_s] & wrong_in_s
        slip_part, slip_steps = products[slips_in_s].sum(axis=0) / steps, int(slips_in_s.sum())
    distances, wrong_modes = {}, {}
    if switch_distance is not None:
        switch_distance = np.asarray(switch_distance, np.int64)
        distances = {"predicted manual": _histogram(switch_distance[wrong & predicted_manual]),
                     "predicted automatic": _histogram(switch_distance[wrong & ~predicted_manual])}
        if timing_slip is not None:
            wrong_modes = wrong_mode_counts(wrong, switch_distance, np.asarray(timing_slip, bool))
    return SigmaEstimate(sigma=action_part + mode_part, action_error_part=action_part,
                         mode_error_part=mode_part, steps=steps,
                         mode_error_steps=int(wrong_in_s.sum()), mask=mask,
                         full_covariance=full_covariance, uses_mode_policy=uses_mode_policy,
                         targets=targets, timing_slip_part=slip_part, timing_slip_steps=slip_steps,
                         wrong_mode_distances=distances, wrong_modes=wrong_modes)


def wrong_mode_counts(wrong: np.ndarray, switch_distance: np.ndarray, timing_slip: np.ndarray) -> dict[str, int]:
    """``SigmaEstimate.wrong_modes`` from per-step arrays (``switch_diagnostics``)."""
    slips = wrong & timing_slip
    away = wrong & ((switch_distance > 1) | (switch_distance < 0))
    return {"steps": len(wrong), "wrong": int(wrong.sum()), "timing_slips": int(slips.sum()),
            "near_switch": int((wrong & ~slips & ~away).sum()), "away_from_switch": int(away.sum())}


# The operators' manual actions --------------------------------------------------------------

class ManualActionQueries:
    """Asks the operators of recorded episodes what they would do by hand
    (``Operator.manual_action``) at the steps where the learned mode policy predicts a manual
    mode the operator was not in.

    One operator per (kind, id) of the episodes' provenance, built from the installed operator of
    that kind for the task: the current code of that kind, whichever version recorded the
    episode. Kinds whose class keeps the base class's "cannot answer" (a person, a replay) or
    that are not installed (imported data) are never constructed; nor is a kind that needs
    options to be built."""

    def __init__(self, task: Task):
        self.task = task
        self._operators: dict[tuple[str, str], Any] = {}
        self._status: dict[tuple[str, str], str] = {}

    def _operator(self, kind: str, operator_id: str):
        key = (kind, operator_id)
        if key not in self._operators:
            self._operators[key], self._status[key] = self._load(kind)
        return self._operators[key]

    def _load(self, kind: str):
        from dipa_cli.operators.base import Operator
        from dipa_cli.operators.registry import OperatorConfigError, load_operator, operator_class

        try:
            cls = operator_class(kind)
        except OperatorConfigError:
            return None, f"no operator {kind!r} is installed"
        if cls.manual_action is Operator.manual_action:
            return None, f"{kind!r} operators cannot say what they would do by hand"
        try:
            return load_operator(kind, self.task), "answers"
        except OperatorConfigError as err:
            return None, str(err)

    def ask(self, episode: Episode, predicted_mode: np.ndarray) -> np.ndarray:
        """(T, A): the operator's manual action in the predicted mode where that mode is manual
        and not the operator's; NaN elsewhere and where the operator cannot answer."""
        out = np.full(episode.action.shape, np.nan)
        operator_mode, _ = episode.operator_labels()
        asked = np.flatnonzero(np.isin(predicted_mode, self.task.manual_modes) & (predicted_mode != operator_mode))
        if len(asked) == 0:
            return out
        operator = self._operator(episode.operator_kind, episode.operator_id)
        if operator is None:
            return out
        for t in asked:
            answer = operator.manual_action(episode.state[t], int(predicted_mode[t]))
            if answer is not None:
                out[t] = answer
        return out

    def provenance(self) -> list[dict[str, str]]:
        """The operators asked: kind, id and whether they answer (or why not)."""
        return [{"kind": kind, "id": operator_id, "status": status}
                for (kind, operator_id), status in sorted(self._status.items())]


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
                 *, decoding: str = DEFAULT_OR_DECODING,
                 queries: ManualActionQueries | None = None) -> dict[str, np.ndarray]:
    """The per-step arrays ``estimate_sigma`` needs, for one system on recorded episodes, with
    o^R decoded by ``decoding`` (``predicted_modes_on_data``); without ``queries`` no operator
    is asked (``queried_action`` all NaN). The demonstrated mode and clean action are the
    operator's (``Episode.operator_labels``): in a takeover episode its intended ones on every
    step, also where the learned system acted."""
    uses_mode_policy = method.sigma_uses_mode_policy
    parts = []
    for ep in episodes:
        demo_mode, clean_action = ep.operator_labels()
        if system.partial_automation:
            predicted = predicted_modes_on_data(system.mode_probs(ep.state), ep.mode,
                                                system.cycle, decoding)
        else:
            predicted = demo_mode
        distance, slip = switch_diagnostics(demo_mode, predicted)
        parts.append({
            "demo_mode": demo_mode,
            "clean_action": clean_action,
            "predicted_mode": predicted,
            "policy_action": system.manual_actions(
                ep.state, _network_modes(predicted, demo_mode, task.manual_modes, uses_mode_policy)),
            "queried_action": (np.full(ep.action.shape, np.nan) if queries is None
                               else queries.ask(ep, predicted)),
            "switch_distance": distance,
            "timing_slip": slip,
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
    pooled = estimate_sigma(**_concatenated(inputs), **common)
    return pooled, per_seed


def _concatenated(inputs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([a[k] for a in inputs]) for k in inputs[0]}


def sigma_diagnostics(estimate: SigmaEstimate, inputs: list[dict[str, np.ndarray]], task: Task,
                      method: Method, queries: ManualActionQueries) -> dict[str, Any]:
    """Provenance beside an estimate: Σ per action dimension with names and units, the
    operators asked, the fallback, and — for a method with the mode policy under partial
    automation — the Σ of each of ``RECORDED_VARIANTS`` on the same inputs with its mode-error
    and timing-slip shares, and with one action network for all manual modes DIPA(-)'s Σ on
    the same systems (``demonstrated`` mask without the mode policy: it does not depend on o^R)."""
    def diagonal(a: np.ndarray | None) -> list[float | None]:
        if a is None:
            return [None] * len(task.action_names)
        return [float(v) for v in (np.diag(a) if estimate.full_covariance else a)]

    per_dimension = [{"name": name, "unit": unit, "variance": v, "std": float(np.sqrt(max(v, 0.0))),
                      "mode_error_part": m, "timing_slip_part": slip}
                     for name, unit, v, m, slip in zip(task.action_names, task.action_units,
                                                       diagonal(estimate.sigma), diagonal(estimate.mode_error_part),
                                                       diagonal(estimate.timing_slip_part))]
    out: dict[str, Any] = {"per_dimension": per_dimension, "operators": queries.provenance()}
    if estimate.mask == "predicted-manual":
        out["fallback"] = FALLBACK
    if task.partial_automation and method.sigma_uses_mode_policy:
        pooled = _concatenated(inputs)
        variants = {}
        for mask in RECORDED_VARIANTS:
            try:
                variant = estimate if mask == estimate.mask else estimate_sigma(
                    **pooled, manual_modes=task.manual_modes, mask=mask, uses_mode_policy=True,
                    full_covariance=estimate.full_covariance)
            except DipaError as err:
                variants[mask] = {"undefined": str(err)}
                continue
            variants[mask] = {"sigma": variant.sigma.tolist(), "trace": _trace(variant.sigma),
                              "steps": variant.steps, "targets": variant.targets,
                              "mode_error_share": variant.share(variant.mode_error_part),
                              "timing_slip_share": variant.share(variant.timing_slip_part)}
        out["variants"] = variants
        if not method.action_policy_per_mode:
            try:
                minus = estimate_sigma(**pooled, manual_modes=task.manual_modes, mask="demonstrated",
                                       uses_mode_policy=False, full_covariance=estimate.full_covariance)
                out["dipa_minus"] = {"sigma": minus.sigma.tolist(), "trace": _trace(minus.sigma),
                                     "steps": minus.steps}
            except DipaError as err:
                out["dipa_minus"] = {"undefined": str(err)}
    return out


def update_disturbance(systems: Sequence[LearnedSystem], episodes: Sequence[Episode], task: Task,
                       method: Method, *, mask: str | None = None, full_covariance: bool = False,
                       decoding: str = DEFAULT_OR_DECODING) -> SigmaEstimate:
    """Σ_{k+1} from the trained systems (one per seed) run on the recorded iteration-k
    episodes: the paper's in-sample estimate, pooled over seeds (``POOLING``), o^R decoded by
    ``decoding`` (``predicted_modes_on_data``). The operators of the episodes answer the
    manual-action queries (``ManualActionQueries``)."""
    mask = resolve_sigma_mask(method, mask)
    check_or_decoding(decoding)
    if not systems:
        raise DipaError("no trained systems to estimate Σ with")
    if not episodes:
        raise DipaError("no episodes to estimate Σ on")
    for system in systems:
        check_system_fits(system, task, method)
    queries = ManualActionQueries(task)
    inputs = [sigma_inputs(s, episodes, task, method, decoding=decoding, queries=queries)
              for s in systems]
    estimate, per_seed = pooled_sigma(inputs, manual_modes=task.manual_modes, mask=mask,
                                      uses_mode_policy=method.sigma_uses_mode_policy,
                                      full_covariance=full_covariance)
    estimate.provenance = {
        "method": method.name,
        "estimate": "in-sample",
        "or_decoding": decoding,
        "constrained_modes": decoding != "free",
        "pooling": POOLING,
        "episodes": episode_ids(episodes),
        "iterations": sorted({int(ep.iteration) for ep in episodes}),
        "seeds": [s.seed for s in systems],
        "checkpoints": [{"dir": str(s.directory), "seed": s.seed, "sha256": s.checkpoint_sha256}
                        for s in systems],
        **sigma_diagnostics(estimate, inputs, task, method, queries),
        "per_seed": [e.to_dict() for e in per_seed],
    }
    return estimate
