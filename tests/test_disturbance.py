"""The Σ estimate on hand-computed arrays and stand-in systems (no training, no torch)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dipa_cli.dataset.episode import Episode
from dipa_cli.errors import DipaError
from dipa_cli.learning.disturbance import (
    FALLBACK,
    ManualActionQueries,
    SigmaEstimate,
    estimate_sigma,
    predicted_modes_on_data,
    resolve_sigma_mask,
    switch_diagnostics,
    update_disturbance,
)
from dipa_cli.methods import get_method
from dipa_cli.operators.scripted import ScriptedOperator
from dipa_cli.tasks import load_task

MANUAL = (0, 2)  # modes 0 manual, 1 auto, 2 manual, 3 auto

# Five steps: t0 both manual; t1 operator manual, predicted auto; t2 both auto;
# t3 operator manual, predicted auto; t4 operator auto, predicted manual.
DEMO = np.array([0, 0, 1, 2, 3])
PRED = np.array([0, 1, 1, 3, 2])
CLEAN = np.array([[1, 0], [0, 1], [2, 0], [1, 1], [-2, 0]], float)
POLICY = np.array([[2, 0], [0, 2], [0, 0], [1, 3], [0, 0]], float)
AUTO_AT_PRED = np.array([[0, 0], [2, 0], [2, 0], [-2, 0], [0, 0]], float)
# The operator's answer to "what would you do by hand in mode 2 at s_4" (asked only at t4, the
# one step predicted manual in a mode the operator was not in).
QUERIED = np.array([[np.nan] * 2] * 4 + [[1, -1]], float)
# â − target with the mode policy, against the recorded action: t0 (2,0)−(1,0)=(1,0);
# t1 auto(1)−(0,1)=(2,−1); t2 auto(1)−(2,0)=(0,0); t3 auto(3)−(1,1)=(−3,−1);
# t4 π−auto(3)=(0,0)−(−2,0)=(2,0). Against the operator's manual action at t4: (0,0)−(1,−1)=(−1,1).


def dipa_estimate(mask, full_covariance=False, predicted=PRED, queried=QUERIED):
    distance, slip = switch_diagnostics(DEMO, predicted)
    return estimate_sigma(demo_mode=DEMO, clean_action=CLEAN, predicted_mode=predicted,
                          policy_action=POLICY, auto_action_at_predicted=AUTO_AT_PRED,
                          queried_action=queried, switch_distance=distance, timing_slip=slip,
                          manual_modes=MANUAL, mask=mask, uses_mode_policy=True,
                          full_covariance=full_covariance)


@pytest.mark.parametrize("mask, sigma, action_part, steps, mode_error_steps", [
    # The paper's: S = {t0, t4} (predicted manual; t1 and t3, predicted automatic, drop out):
    # (1,0) recorded at t0, (1,1) against the operator's manual action at t4, over 2
    ("predicted-manual", [1.0, 0.5], [0.5, 0.0], 2, 1),
    # S = {t0, t4} against the recorded action (the automatic one at t4): (1,0)+(4,0) over 2
    ("predicted-recorded", [2.5, 0.0], [0.5, 0.0], 2, 1),
    # S = {t0, t1, t3, t4}: squared errors (1,0)+(4,1)+(9,1)+(4,0) = (18, 2), over 4
    ("union-recorded", [4.5, 0.5], [0.25, 0.0], 4, 3),
    # S = {t0, t1, t3}: (1,0)+(4,1)+(9,1) over 3
    ("demonstrated", [14 / 3, 2 / 3], [1 / 3, 0.0], 3, 2),
    # every step; t2 adds (0,0): (18, 2) over 5
    ("all", [3.6, 0.4], [0.2, 0.0], 5, 3),
])
def test_dipa_masks(mask, sigma, action_part, steps, mode_error_steps):
    est = dipa_estimate(mask)
    np.testing.assert_allclose(est.sigma, sigma)
    np.testing.assert_allclose(est.action_error_part, action_part)
    np.testing.assert_allclose(est.mode_error_part, np.subtract(sigma, action_part), atol=1e-12)
    assert (est.steps, est.mode_error_steps, est.mask) == (steps, mode_error_steps, mask)


def test_without_mode_policy_compares_the_action_policy_everywhere():
    # DIPA(-): â = π(s) on demonstrated manual steps t0, t1, t3:
    # (2,0)−(1,0)=(1,0); (0,2)−(0,1)=(0,1); (1,3)−(1,1)=(0,2) → (1, 5) over 3
    est = estimate_sigma(demo_mode=DEMO, clean_action=CLEAN, predicted_mode=PRED,
                         policy_action=POLICY, manual_modes=MANUAL, mask="demonstrated",
                         uses_mode_policy=False)
    np.testing.assert_allclose(est.sigma, [1 / 3, 5 / 3])
    # t1 and t3 had a wrong predicted mode: their share is reported as the mode-error part.
    np.testing.assert_allclose(est.action_error_part, [1 / 3, 0])
    np.testing.assert_allclose(est.mode_error_part, [0, 5 / 3])


def test_the_papers_estimator_counts_its_targets_and_drops_what_the_operator_cannot_answer():
    est = dipa_estimate("predicted-manual")
    assert est.targets == {"recorded": 1, "queried": 1, "fallback": 0}
    # t4 (operator in 3, predicted 2) is one step after the operator's switch 2 → 3: a timing slip
    np.testing.assert_allclose(est.timing_slip_part, est.mode_error_part)
    assert est.timing_slip_steps == 1
    unanswered = dipa_estimate("predicted-manual", queried=np.full_like(QUERIED, np.nan))
    np.testing.assert_allclose(unanswered.sigma, [1.0, 0.0])  # S = {t0}: (1,0) over 1
    assert unanswered.targets == {"recorded": 1, "queried": 0, "fallback": 1}
    assert (unanswered.steps, unanswered.mode_error_steps) == (1, 0)
    with pytest.raises(ValueError, match="queried_action"):
        dipa_estimate("predicted-manual", queried=None)


def test_full_covariance_is_the_mean_outer_product():
    est = dipa_estimate("union-recorded", full_covariance=True)
    # outer products of (1,0), (2,−1), (−3,−1), (2,0) sum to [[18, 1], [1, 2]]
    np.testing.assert_allclose(est.sigma, [[4.5, 0.25], [0.25, 0.5]])
    np.testing.assert_allclose(est.action_error_part, [[0.25, 0], [0, 0]])
    np.testing.assert_allclose(est.mode_error_part, [[4.25, 0.25], [0.25, 0.5]])
    np.testing.assert_allclose(np.diag(est.sigma), dipa_estimate("union-recorded").sigma)
    assert est.full_covariance
    paper = dipa_estimate("predicted-manual", full_covariance=True)
    # outer products of (1,0) and (−1,1): [[2, −1], [−1, 1]] over 2
    np.testing.assert_allclose(paper.sigma, [[1.0, -0.5], [-0.5, 0.5]])


def _key_property_data():
    """A nearly perfect action policy (error 0.1 on manual steps) and large automatic actions."""
    demo = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    auto = {1: [5.0, 0.5], 3: [-5.0, -0.5]}
    manual = np.isin(demo, MANUAL)[:, None]
    clean = np.array([[0.1, 0.1] if m in MANUAL else auto[m] for m in demo])
    policy = np.where(manual, clean + 0.1, 0.2)
    return demo, clean, policy, auto


def _sigma(mask, predicted, *, queried=None, uses_mode_policy=True):
    demo, clean, policy, auto = _key_property_data()
    distance, slip = switch_diagnostics(demo, predicted)
    return estimate_sigma(
        demo_mode=demo, clean_action=clean, predicted_mode=predicted, policy_action=policy,
        auto_action_at_predicted=np.array([auto.get(int(m), [0, 0]) for m in predicted]),
        queried_action=np.full(clean.shape, np.nan) if queried is None else queried,
        switch_distance=distance, timing_slip=slip, manual_modes=MANUAL, mask=mask,
        uses_mode_policy=uses_mode_policy)


def test_a_wrong_manual_prediction_adds_the_deviation_from_the_operators_manual_action():
    demo = _key_property_data()[0]
    wrong = demo.copy()
    wrong[3] = 2  # the operator ran mode 1 (automatic, ΔX = 5); the mode policy says mode 2
    queried = np.full((8, 2), np.nan)
    queried[3] = (0.5, 0.2)  # what the operator would do by hand in mode 2 at s_3; π(s_3) = (0.2, 0.2)
    est = _sigma("predicted-manual", wrong, queried=queried)
    # S = {0, 1, 3, 4, 5}: four steps of (0.1)² and (0.2 − 0.5, 0.2 − 0.2)² = (0.09, 0) at t3, over 5
    np.testing.assert_allclose(est.sigma, [(4 * 0.01 + 0.09) / 5, 4 * 0.01 / 5])
    np.testing.assert_allclose(est.mode_error_part, [0.09 / 5, 0.0], atol=1e-15)
    np.testing.assert_allclose(est.action_error_part, [0.04 / 5, 0.04 / 5])
    assert est.targets == {"recorded": 4, "queried": 1, "fallback": 0}
    # t3 is the step before the operator's switch 1 → 2: a one-step lead, a timing slip
    np.testing.assert_allclose(est.timing_slip_part, est.mode_error_part)
    assert est.timing_slip_steps == 1 and est.wrong_mode_distances["predicted manual"] == {"1": 1}
    # Against the recorded action, the automatic ΔX = 5 enters: (0.2 − 5)² = 23.04
    recorded = _sigma("predicted-recorded", wrong)
    np.testing.assert_allclose(recorded.sigma, [(0.04 + 23.04) / 5, (0.04 + 0.09) / 5])


def test_a_wrong_automatic_prediction_on_a_manual_step_drops_the_step():
    demo = _key_property_data()[0]
    wrong = demo.copy()
    wrong[1] = 1  # the operator was in mode 0 (manual); the mode policy switched one step early
    est = _sigma("predicted-manual", wrong)
    np.testing.assert_allclose(est.sigma, [0.01, 0.01])  # S = {0, 4, 5}, each (0.1)²
    assert (est.steps, est.mode_error_steps) == (3, 0)
    assert est.targets == {"recorded": 3, "queried": 0, "fallback": 0}
    assert est.wrong_mode_distances == {"predicted manual": {}, "predicted automatic": {"1": 1}}
    assert _sigma("predicted-manual", demo).steps == 4
    # union-recorded compares the automatic action there: (5 − 0.1, 0.5 − 0.1)² over S = {0, 1, 4, 5}
    np.testing.assert_allclose(_sigma("union-recorded", wrong).sigma,
                               [(0.03 + 4.9 ** 2) / 4, (0.03 + 0.4 ** 2) / 4])


@pytest.mark.parametrize("wrong_step, wrong_mode", [(1, 1), (2, 2)])
def test_dipa_minus_ignores_the_mode_policy(wrong_step, wrong_mode):
    demo = _key_property_data()[0]
    wrong = demo.copy()
    wrong[wrong_step] = wrong_mode
    for predicted in (demo, wrong):
        est = _sigma("demonstrated", predicted, uses_mode_policy=False)
        np.testing.assert_allclose(est.sigma, [0.01, 0.01])  # demonstrated manual steps, (0.1)² each
        assert est.steps == 4 and est.targets == {"recorded": 4, "queried": 0, "fallback": 0}


def test_switch_diagnostics_measure_the_distance_to_the_nearest_demonstrated_switch():
    demo = [0, 0, 1, 1, 1, 2]      # switches into t2 and t5
    pred = [0, 1, 0, 1, 2, 2]      # t1 one step early, t2 one step late, t4 one step early
    distance, slip = switch_diagnostics(demo, pred)
    np.testing.assert_array_equal(distance, [2, 1, 1, 2, 1, 1])
    np.testing.assert_array_equal(slip, [False, True, True, False, True, False])
    distance, slip = switch_diagnostics([0, 0, 0, 0, 1], [0, 1, 0, 0, 1])  # three steps early
    np.testing.assert_array_equal(distance, [4, 3, 2, 1, 1])
    assert not slip.any()
    distance, slip = switch_diagnostics([1, 1, 1], [1, 2, 1])  # no switch in the episode
    np.testing.assert_array_equal(distance, [-1, -1, -1])
    assert not slip.any()


class StubSystem:
    """Stands in for a trained ``LearnedSystem``: fixed random linear maps of the state give the
    mode probabilities and the manual actions."""

    def __init__(self, task, method, seed):
        rng = np.random.default_rng(seed)
        self.method, self.task_name, self.modes, self.cycle = method.name, task.name, task.modes, task.cycle
        self.state_names, self.action_names = list(task.state_names), list(task.action_names)
        self.partial_automation, self.seed = True, seed
        self.directory, self.checkpoint_sha256 = Path(f"stub-{seed}"), f"{seed:064d}"
        self._mode_map = rng.normal(0, 0.3, (len(task.state_names), len(task.modes)))
        self._action_map = rng.normal(0, 0.1, (len(task.state_names), len(task.action_names)))
        self._mode_offset = rng.normal(0, 1, (len(task.modes), len(task.action_names)))

    def mode_probs(self, states):
        logits = np.asarray(states, np.float64) @ self._mode_map
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)

    def manual_actions(self, states, modes):
        return np.asarray(states, np.float64) @ self._action_map + self._mode_offset[np.asarray(modes)]


def _pick_place_episodes():
    """Three short recorded-looking pick-and-place episodes (N = 1), the last by a person."""
    rng = np.random.default_rng(5)
    episodes = []
    for i, kind in enumerate(("scripted", "scripted", "human")):
        mode = np.repeat([0, 1, 2, 3, 0], rng.integers(2, 6, 5))
        state = np.column_stack([rng.uniform(-30, 30, len(mode)), rng.uniform(-4, 4, len(mode)),
                                 rng.uniform(1, 8, len(mode)), rng.uniform(0, 1, len(mode)),
                                 rng.uniform(-27, -23, len(mode)), rng.uniform(-2, 2, len(mode)),
                                 np.full(len(mode), 2.0), np.zeros(len(mode))])
        action = rng.normal(0, 2, (len(mode), 4))
        episodes.append(Episode(state=state, action=action, disturbance=np.zeros_like(action), mode=mode,
                                iteration=1, operator_kind=kind, operator_id=f"{kind}-{i}", index=i))
    return episodes


def _sigmas_by_plain_loops(systems, episodes, task):
    """Σ of predicted-manual (the paper's), predicted-recorded and union-recorded, step by step."""
    operator = ScriptedOperator(task)
    sums = {m: np.zeros(4) for m in ("predicted-manual", "predicted-recorded", "union-recorded")}
    counts = {m: 0 for m in sums}
    slips = np.zeros(4)
    targets = {"recorded": 0, "queried": 0, "fallback": 0}
    for system in systems:
        for ep in episodes:
            probs = system.mode_probs(ep.state)
            previous = task.cycle[0]
            for t in range(len(ep)):
                following = task.next_mode(previous)
                predicted = following if probs[t][following] > probs[t][previous] else previous
                previous = demo = int(ep.mode[t])
                clean = ep.action[t].astype(np.float64)
                if task.is_manual(predicted):
                    policy = system.manual_actions(ep.state[t:t + 1], [predicted])[0]
                    sums["predicted-recorded"] += (policy - clean) ** 2
                    counts["predicted-recorded"] += 1
                    sums["union-recorded"] += (policy - clean) ** 2
                    counts["union-recorded"] += 1
                    if predicted == demo:
                        target, kind = clean, "recorded"
                    else:
                        answers = ep.operator_kind == "scripted"
                        answer = operator.manual_action(ep.state[t], predicted) if answers else None
                        target, kind = (None, "fallback") if answer is None else (answer, "queried")
                    targets[kind] += 1
                    if target is not None:
                        sums["predicted-manual"] += (policy - target) ** 2
                        counts["predicted-manual"] += 1
                        lead = t + 1 < len(ep) and ep.mode[t + 1] != demo and predicted == ep.mode[t + 1]
                        lag = t > 0 and ep.mode[t - 1] != demo and predicted == ep.mode[t - 1]
                        if predicted != demo and (lead or lag):
                            slips += (policy - target) ** 2
                elif task.is_manual(demo):
                    sums["union-recorded"] += (task.auto_action(predicted, ep.state[t]) - clean) ** 2
                    counts["union-recorded"] += 1
    sigmas = {m: sums[m] / counts[m] for m in sums}
    return sigmas, targets, slips / counts["predicted-manual"]


def test_the_papers_sigma_matches_a_step_by_step_computation():
    task, method = load_task("pick_place", n_objects=1), get_method("dipa")
    episodes = _pick_place_episodes()
    systems = [StubSystem(task, method, seed) for seed in (0, 1)]
    est = update_disturbance(systems, episodes, task, method)
    sigmas, targets, slip_part = _sigmas_by_plain_loops(systems, episodes, task)
    assert est.mask == "predicted-manual"
    np.testing.assert_allclose(est.sigma, sigmas["predicted-manual"], rtol=1e-9)
    assert est.targets == targets and min(targets.values()) > 0  # every kind of target occurs
    np.testing.assert_allclose(est.timing_slip_part, slip_part, rtol=1e-9, atol=1e-12)
    variants = est.provenance["variants"]
    for mask in ("predicted-recorded", "union-recorded"):
        np.testing.assert_allclose(variants[mask]["sigma"], sigmas[mask], rtol=1e-9)
    assert variants["predicted-manual"]["sigma"] == est.sigma.tolist()
    assert est.provenance["fallback"] == FALLBACK
    statuses = {o["kind"]: o["status"] for o in est.provenance["operators"]}
    assert statuses["scripted"] == "answers" and "cannot say" in statuses["human"]
    dims = est.provenance["per_dimension"]
    assert [(d["name"], d["unit"]) for d in dims] == [("delta.x", "cm"), ("delta.y", "cm"), ("delta.z", "cm"),
                                                      ("delta.theta", "rad")]
    np.testing.assert_allclose([d["std"] ** 2 for d in dims], est.sigma)
    json.dumps(est.to_dict())


def test_an_operator_that_is_not_installed_or_cannot_be_built_does_not_answer():
    task, method = load_task("pick_place", n_objects=1), get_method("dipa")
    episodes = _pick_place_episodes()
    for ep in episodes:
        ep.operator_kind = "imported"
    est = update_disturbance([StubSystem(task, method, 0)], episodes, task, method)
    assert est.targets["queried"] == 0 and est.targets["fallback"] > 0
    assert est.provenance["operators"][0]["status"] == "no operator 'imported' is installed"
    queries = ManualActionQueries(load_task("reach"))
    episode = Episode(state=np.zeros((2, 5)), action=np.zeros((2, 3)), disturbance=np.zeros((2, 3)),
                      mode=[1, 1], iteration=1, operator_kind="replay", operator_id="replay:x")
    assert np.isnan(queries.ask(episode, np.array([0, 0]))).all()
    assert "cannot say" in queries.provenance()[0]["status"]


def test_predicted_modes_use_the_previous_demonstrated_mode_as_current():
    probs = np.array([[0.1, 0.2, 0.1, 0.6],     # current 0 (cycle start): 1 beats 0
                      [0.7, 0.2, 0.05, 0.05],   # current 0: stays
                      [0.3, 0.3, 0.4, 0.0],     # current 0: tie with next → stays
                      [0.5, 0.2, 0.3, 0.0]])    # current 1: 2 beats 1, though 0 is top
    demo = np.array([0, 0, 1, 1])
    cycle = (0, 1, 2, 3)
    np.testing.assert_array_equal(predicted_modes_on_data(probs, demo, cycle), [1, 0, 0, 2])
    np.testing.assert_array_equal(predicted_modes_on_data(probs, demo, cycle, "free"),
                                  [3, 0, 2, 0])


def test_predicted_modes_wrap_around_the_cycle():
    probs = np.array([[0.0, 0.0, 0.0, 1.0], [0.6, 0.0, 0.0, 0.4]])
    # step 0: current = cycle[0] = 0, next 1 (p 0) → stays 0; step 1: current 3 → next 0 wins
    np.testing.assert_array_equal(predicted_modes_on_data(probs, np.array([3, 3]), (0, 1, 2, 3)),
                                  [0, 0])


def test_estimate_round_trips_through_json():
    est = dipa_estimate("predicted-manual", full_covariance=True)
    est.provenance = {"seeds": [0, 1]}
    d = json.loads(json.dumps(est.to_dict()))
    back = SigmaEstimate.from_dict(d)
    np.testing.assert_array_equal(back.sigma, est.sigma)
    np.testing.assert_array_equal(back.mode_error_part, est.mode_error_part)
    np.testing.assert_array_equal(back.timing_slip_part, est.timing_slip_part)
    assert (back.steps, back.mask, back.full_covariance, back.provenance, back.targets) == \
        (2, "predicted-manual", True, {"seeds": [0, 1]}, {"recorded": 1, "queried": 1, "fallback": 0})
    assert back.wrong_mode_distances == est.wrong_mode_distances
    # an estimate written before the targets and timing slips were recorded
    old = {k: v for k, v in d.items() if k not in ("targets", "timing_slip_part", "timing_slip_steps",
                                                   "wrong_mode_distances")}
    assert SigmaEstimate.from_dict(dict(old, mask="union")).timing_slip_part is None


def test_errors():
    with pytest.raises(DipaError, match="no steps"):
        estimate_sigma(demo_mode=[1, 3], clean_action=np.zeros((2, 2)), predicted_mode=[1, 3],
                       policy_action=np.zeros((2, 2)), manual_modes=MANUAL,
                       mask="demonstrated", uses_mode_policy=False)
    with pytest.raises(DipaError, match="unknown Σ mask"):
        dipa_estimate("manual")
    with pytest.raises(DipaError, match="no disturbance"):
        resolve_sigma_mask(get_method("bcpa"), None)
    assert resolve_sigma_mask(get_method("dipa"), None) == "predicted-manual"
    assert resolve_sigma_mask(get_method("dipa"), "union-recorded") == "union-recorded"
    with pytest.raises(DipaError, match="'union' is now 'union-recorded'"):
        resolve_sigma_mask(get_method("dipa"), "union")


def test_disturbance_module_does_not_import_torch():
    code = ("import sys, dipa_cli.learning.disturbance, dipa_cli.learning.system; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
