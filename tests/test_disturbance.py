"""The Σ estimate on hand-computed arrays (no training, no torch)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from dipa_cli.errors import DipaError
from dipa_cli.learning.disturbance import (SigmaEstimate, estimate_sigma, predicted_modes_on_data,
                                           resolve_sigma_mask)
from dipa_cli.methods import get_method

MANUAL = (0, 2)  # modes 0 manual, 1 auto, 2 manual, 3 auto

# Five steps: t0 both manual; t1 operator manual, predicted auto; t2 both auto;
# t3 operator manual, predicted auto; t4 operator auto, predicted manual.
DEMO = np.array([0, 0, 1, 2, 3])
PRED = np.array([0, 1, 1, 3, 2])
CLEAN = np.array([[1, 0], [0, 1], [2, 0], [1, 1], [-2, 0]], float)
POLICY = np.array([[2, 0], [0, 2], [0, 0], [1, 3], [0, 0]], float)
AUTO_AT_PRED = np.array([[0, 0], [2, 0], [2, 0], [-2, 0], [0, 0]], float)
# DIPA's â − a*: t0 (2,0)−(1,0)=(1,0); t1 auto(1)−(0,1)=(2,−1); t2 auto(1)−(2,0)=(0,0);
# t3 auto(3)−(1,1)=(−3,−1); t4 π−auto(3)=(0,0)−(−2,0)=(2,0).


def dipa_estimate(mask, full_covariance=False, predicted=PRED):
    return estimate_sigma(demo_mode=DEMO, clean_action=CLEAN, predicted_mode=predicted,
                          policy_action=POLICY, auto_action_at_predicted=AUTO_AT_PRED,
                          manual_modes=MANUAL, mask=mask, uses_mode_policy=True,
                          full_covariance=full_covariance)


@pytest.mark.parametrize("mask, sigma, action_part, steps, mode_error_steps", [
    # S = {t0, t1, t3, t4}: squared errors (1,0)+(4,1)+(9,1)+(4,0) = (18, 2), over 4
    ("union", [4.5, 0.5], [0.25, 0.0], 4, 3),
    # S = {t0, t4}: (1,0)+(4,0) over 2
    ("predicted", [2.5, 0.0], [0.5, 0.0], 2, 1),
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


def test_full_covariance_is_the_mean_outer_product():
    est = dipa_estimate("union", full_covariance=True)
    # outer products of (1,0), (2,−1), (−3,−1), (2,0) sum to [[18, 1], [1, 2]]
    np.testing.assert_allclose(est.sigma, [[4.5, 0.25], [0.25, 0.5]])
    np.testing.assert_allclose(est.action_error_part, [[0.25, 0], [0, 0]])
    np.testing.assert_allclose(est.mode_error_part, [[4.25, 0.25], [0.25, 0.5]])
    np.testing.assert_allclose(np.diag(est.sigma), dipa_estimate("union").sigma)
    assert est.full_covariance


def _key_property_data():
    """A nearly perfect action policy (error 0.1 on manual steps) and large automatic actions."""
    demo = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    auto = {1: [1.0, 0.5], 3: [-1.0, -0.5]}
    manual = np.isin(demo, MANUAL)[:, None]
    clean = np.array([[0.1, 0.1] if m in MANUAL else auto[m] for m in demo])
    policy = np.where(manual, clean + 0.1, 0.2)
    return demo, clean, policy, auto


def _sigma(method_name, predicted):
    demo, clean, policy, auto = _key_property_data()
    method = get_method(method_name)
    return estimate_sigma(
        demo_mode=demo, clean_action=clean, predicted_mode=predicted, policy_action=policy,
        auto_action_at_predicted=np.array([auto.get(int(m), [0, 0]) for m in predicted]),
        manual_modes=MANUAL, mask=method.sigma_mask,
        uses_mode_policy=method.sigma_uses_mode_policy).sigma


@pytest.mark.parametrize("wrong_step, wrong_mode", [
    (1, 1),  # the operator was manual (mode 0), predicted automatic: "fatal false prediction"
    (3, 2),  # the operator was automatic (mode 1), predicted manual
])
def test_wrong_mode_predictions_raise_sigma_under_dipa_only(wrong_step, wrong_mode):
    demo = _key_property_data()[0]
    wrong = demo.copy()
    wrong[wrong_step] = wrong_mode
    dipa_right, dipa_wrong = _sigma("dipa", demo), _sigma("dipa", wrong)
    assert np.all(dipa_wrong > 2 * dipa_right)
    np.testing.assert_array_equal(_sigma("dipa-minus", wrong), _sigma("dipa-minus", demo))


def test_predicted_modes_use_the_previous_demonstrated_mode_as_current():
    probs = np.array([[0.1, 0.2, 0.1, 0.6],     # current 0 (cycle start): 1 beats 0
                      [0.7, 0.2, 0.05, 0.05],   # current 0: stays
                      [0.3, 0.3, 0.4, 0.0],     # current 0: tie with next → stays
                      [0.5, 0.2, 0.3, 0.0]])    # current 1: 2 beats 1, though 0 is top
    demo = np.array([0, 0, 1, 1])
    cycle = (0, 1, 2, 3)
    np.testing.assert_array_equal(predicted_modes_on_data(probs, demo, cycle), [1, 0, 0, 2])
    np.testing.assert_array_equal(predicted_modes_on_data(probs, demo, cycle, constrained=False),
                                  [3, 0, 2, 0])


def test_predicted_modes_wrap_around_the_cycle():
    probs = np.array([[0.0, 0.0, 0.0, 1.0], [0.6, 0.0, 0.0, 0.4]])
    # step 0: current = cycle[0] = 0, next 1 (p 0) → stays 0; step 1: current 3 → next 0 wins
    np.testing.assert_array_equal(predicted_modes_on_data(probs, np.array([3, 3]), (0, 1, 2, 3)),
                                  [0, 0])


def test_estimate_round_trips_through_json():
    est = dipa_estimate("union", full_covariance=True)
    est.provenance = {"seeds": [0, 1]}
    d = json.loads(json.dumps(est.to_dict()))
    back = SigmaEstimate.from_dict(d)
    np.testing.assert_array_equal(back.sigma, est.sigma)
    np.testing.assert_array_equal(back.mode_error_part, est.mode_error_part)
    assert (back.steps, back.mask, back.full_covariance, back.provenance) == \
        (4, "union", True, {"seeds": [0, 1]})


def test_errors():
    with pytest.raises(DipaError, match="no steps"):
        estimate_sigma(demo_mode=[1, 3], clean_action=np.zeros((2, 2)), predicted_mode=[1, 3],
                       policy_action=np.zeros((2, 2)), manual_modes=MANUAL,
                       mask="demonstrated", uses_mode_policy=False)
    with pytest.raises(DipaError, match="unknown Σ mask"):
        dipa_estimate("manual")
    with pytest.raises(DipaError, match="no disturbance"):
        resolve_sigma_mask(get_method("bcpa"), None)
    assert resolve_sigma_mask(get_method("dipa"), None) == "union"
    assert resolve_sigma_mask(get_method("dipa"), "predicted") == "predicted"


def test_disturbance_module_does_not_import_torch():
    code = ("import sys, dipa_cli.learning.disturbance, dipa_cli.learning.system; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
