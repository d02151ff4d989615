"""The pre-registered pick-and-place comparisons, decided from runs' stored results."""

from pathlib import Path

import numpy as np

from dipa_cli.report.claims import (
    PICK_PLACE_CLAIMS,
    SIGMA,
    SOIL_FLATTEN_CLAIMS,
    SUCCESS,
    UNTESTABLE_CEILING,
    UNTESTABLE_FLOOR,
    Cell,
    Claim,
    decide,
    final_successes,
    verdict_rows,
)
from dipa_cli.report.intervals import HELD, NOT_HELD, UNRESOLVED
from dipa_cli.report.results import RunResult

ACTIONS = ["delta.x", "delta.y", "delta.z", "delta.theta"]


def fake_run(method, n, seed, successes, sigma=(0.0, 0.0, 0.0, 0.0), threshold="xl"):
    per_episode = [{"success": bool(s), "episode": i} for i, s in enumerate(successes)]
    metrics = {"iteration": 5, "success_rate": float(np.mean(successes)), "per_episode": per_episode,
               "constrained_decoding": True, "task_config": {"n_objects": n, "threshold": threshold}}
    history = [{"iteration": 1, "sigma": [0.0] * 4, "provenance": {"source": "initial"}},
               {"iteration": 5, "sigma": list(sigma), "provenance": {"source": "estimate"}}]
    return RunResult(name=f"{method}-{n}-{seed}", root=Path("."), task="pick_place",
                     task_config={"n_objects": n, "threshold": threshold}, method=method, mask=None, seed=seed,
                     state_names=[], action_names=ACTIONS, modes=[], sigma_history=history, episodes=[],
                     evaluations={"iter-005": metrics})


def test_success_and_sigma_claims_get_verdicts_from_intervals():
    rng = np.random.default_rng(0)
    runs = [fake_run("dipa", 3, s, rng.random(30) < 0.9, sigma=(1, 1, 1, 5)) for s in range(10)]
    runs += [fake_run("dipa-minus", 3, s, rng.random(30) < 0.3, sigma=(2, 2, 2, 0)) for s in range(10)]
    runs += [fake_run("bcpa", 3, s, rng.random(30) < 0.88) for s in range(10)]
    by_name = {v.claim.name: v for v in decide(runs)}
    assert by_name["DIPA > DIPA(-) at N = 3"].verdict == HELD
    assert by_name["DIPA > BCPA at N = 3"].verdict == UNRESOLVED
    # Σ on the position deltas only: DIPA 3 < DIPA(-) 6 although DIPA's θ entry is large
    assert by_name["Σ: DIPA > DIPA(-) at N = 3"].verdict == NOT_HELD
    assert by_name["DART > BC at N = 1"].verdict == "not measured"
    rows = verdict_rows(list(by_name.values()))
    assert len(rows) == len(PICK_PLACE_CLAIMS) and all(len(r) == 5 for r in rows)


def test_drop_claims_compare_the_losses():
    runs = []
    for s in range(6):
        runs += [fake_run("dipa", 2, s, [1] * 30), fake_run("dipa", 2, s, [1] * 27 + [0] * 3, threshold="xs"),
                 fake_run("bcpa", 2, s, [1] * 30), fake_run("bcpa", 2, s, [1] * 10 + [0] * 20, threshold="xs")]
    claim = Claim("drop", "", SUCCESS, Cell("dipa", 2), Cell("bcpa", 2), Cell("dipa", 2, "xs"), Cell("bcpa", 2, "xs"))
    (v,) = decide(runs, [claim])
    assert v.verdict == HELD
    assert abs(v.comparison.difference.mean - (20 / 30 - 3 / 30)) < 1e-9


def test_a_cell_without_runs_is_not_measured():
    claim = Claim("x", "", SIGMA, Cell("dart", 1), Cell("dipa", 1))
    (v,) = decide([fake_run("dipa", 1, 0, [1])], [claim])
    assert v.verdict == "not measured" and v.comparison is None


def test_cells_of_fewer_runs_than_the_minimum_get_no_verdict():
    runs = [fake_run("dart", 1, s, [1] * 30, sigma=(9, 9, 9, 0)) for s in range(4)]
    runs += [fake_run("dipa", 1, s, [1] * 30, sigma=(1, 1, 1, 0)) for s in range(10)]
    claim = Claim("x", "", SIGMA, Cell("dart", 1), Cell("dipa", 1))
    (v,) = decide(runs, [claim])
    assert v.comparison.verdict == HELD and v.verdict.startswith("too few runs")


def soil_run(task, method, seed, early, final, sigma):
    def metrics(iteration, successes):
        return {"iteration": iteration, "success_rate": float(np.mean(successes)), "constrained_decoding": True,
                "task_config": {},
                "per_episode": [{"success": bool(s), "episode": i} for i, s in enumerate(successes)]}
    history = [{"iteration": 1, "sigma": [0.0] * 4, "provenance": {"source": "initial"}},
               {"iteration": 5, "sigma": list(sigma), "provenance": {"source": "estimate"}}]
    return RunResult(name=f"{method}-{seed}", root=Path("."), task=task, task_config={}, method=method, mask=None,
                     seed=seed, state_names=[],
                     action_names=["velocity.x", "velocity.y", "velocity.z", "velocity.theta"],
                     modes=[], sigma_history=history, episodes=[],
                     evaluations={"iter-002": metrics(2, early), "iter-005": metrics(5, final)})


def test_soil_claims_are_the_runs_tasks_and_read_the_second_iterations_success():
    runs = [soil_run("soil_flatten", "dipa", s, [1] * 9 + [0], [1] * 30, (1, 1, 1, 0)) for s in range(6)]
    # DIPA(-) ends as high but starts lower: only the claim about iteration 2 separates them
    runs += [soil_run("soil_flatten", "dipa-minus", s, [1] * 2 + [0] * 8, [1] * 30, (1, 1, 1, 50)) for s in range(6)]
    by_name = {v.claim.name: v for v in decide(runs)}
    assert set(by_name) == {c.name for c in SOIL_FLATTEN_CLAIMS}
    assert by_name["DIPA > DIPA(-) after iteration 2"].verdict == HELD
    assert abs(by_name["DIPA > DIPA(-) after iteration 2"].comparison.difference.mean - 0.7) < 1e-9
    # Σ on the bucket's position velocities: equal although DIPA(-)'s θ entry is large
    assert by_name["Σ: DIPA > DIPA(-)"].verdict == UNRESOLVED
    assert by_name["DIPA > BCPA"].verdict == "not measured"
    # a pick-and-place cell never takes a soil run
    assert not Cell("dipa", 3).holds(runs[0]) and not Cell("dipa", task="soil_fill").holds(runs[0])
    assert decide([soil_run("reach", "dipa", 0, [1], [1], (0, 0, 0, 0))]) == []


def test_cells_at_zero_or_at_one_hundred_percent_are_untestable():
    runs = [fake_run(m, 1, s, [0] * 30) for m in ("dart", "bc") for s in range(10)]
    runs += [fake_run(m, 3, s, [1] * 30) for m in ("dipa", "dipa-minus") for s in range(10)]
    runs += [fake_run("bcpa", 3, s, [1] * 29 + [0] if s == 0 else [1] * 30) for s in range(10)]
    by_name = {v.claim.name: v for v in decide(runs)}
    assert by_name["DART > BC at N = 1"].verdict == UNTESTABLE_FLOOR
    assert by_name["DIPA > DIPA(-) at N = 3"].verdict == UNTESTABLE_CEILING
    # one failed episode in one cell: the comparison could tell, and does not
    assert by_name["DIPA > BCPA at N = 3"].verdict == UNRESOLVED
    rows = {r[0]: r for r in verdict_rows(list(by_name.values()))}
    assert rows["DART > BC at N = 1"][4] == "untestable (floor)"
    # Σ at 0 in both cells is a level, not a floor of success
    sigma = Claim("x", "", SIGMA, Cell("dart", 1), Cell("bc", 1))
    assert decide(runs, [sigma])[0].verdict == UNRESOLVED


def _seed_spread_runs(seeds_b=range(10), episodes_b=30):
    """Ten seeds whose success ranges from 10 % to 90 %; DIPA wins 3 more of the same 30 test
    episodes than DIPA(-) in every seed."""
    rng = np.random.default_rng(0)
    runs = []
    for seed, seed_b, rate in zip(range(10), seeds_b, np.linspace(0.1, 0.9, 10)):
        outcomes = (rng.random(30) < rate).astype(float)
        better = outcomes.copy()
        better[np.flatnonzero(outcomes == 0)[:3]] = 1.0
        runs += [fake_run("dipa", 3, seed, better), fake_run("dipa-minus", 3, seed_b, outcomes[:episodes_b])]
    return runs


def test_cells_that_share_seeds_are_compared_paired():
    claim = PICK_PLACE_CLAIMS[0]
    assert claim.name == "DIPA > DIPA(-) at N = 3"
    (v,) = decide(_seed_spread_runs(), [claim])
    assert v.comparison.paired and v.verdict == HELD
    assert v.comparison.unpaired.verdict == UNRESOLVED
    assert abs(v.comparison.difference.mean - 0.1) < 1e-9
    (row,) = verdict_rows([v])
    assert row[3].startswith("paired: 10 % [") and "; unpaired: 10 % [" in row[3]


def test_cells_without_common_seeds_or_test_episodes_are_compared_unpaired():
    claim = PICK_PLACE_CLAIMS[0]
    for runs in (_seed_spread_runs(seeds_b=range(10, 20)), _seed_spread_runs(episodes_b=29)):
        (v,) = decide(runs, [claim])
        assert not v.comparison.paired and v.comparison.unpaired is None and v.verdict == UNRESOLVED
    # the same seeds in two task variants are not common random numbers of one comparison
    runs = [r for r in _seed_spread_runs() if r.method == "dipa"]
    runs += [fake_run("dipa", 3, s, final_successes(r), threshold="xs")
             for s, r in enumerate(runs)]
    (v,) = decide(runs, [Claim("x", "", SUCCESS, Cell("dipa", 3), Cell("dipa", 3, "xs"))])
    assert not v.comparison.paired


def test_paired_sigma_claims_compare_per_seed():
    """Σ levels spread over a factor of 3 across seeds, DIPA 5 % above DIPA(-) in each."""
    levels = np.linspace(1.0, 3.0, 10)
    runs = [fake_run("dipa", 3, s, [1], sigma=(1.05 * x, 0, 0, 0)) for s, x in enumerate(levels)]
    runs += [fake_run("dipa-minus", 3, s, [1], sigma=(x, 0, 0, 0)) for s, x in enumerate(levels)]
    by_name = {v.claim.name: v for v in decide(runs)}
    v = by_name["Σ: DIPA > DIPA(-) at N = 3"]
    assert v.comparison.paired and v.verdict == HELD and v.comparison.unpaired.verdict == UNRESOLVED


def test_runs_of_another_operator_are_another_cell():
    """Runs whose operator drove with varied heights are neither taken by the paper's cells nor
    merged with fixed-height runs in the report's tables."""
    from dipa_cli.tasks.pick_place import PickPlaceTask

    fixed = fake_run("bc", 1, 0, [1] * 30)
    varied = fake_run("bc", 1, 1, [1] * 30)
    varied.task_config["operator_heights"] = "varied"
    assert Cell("bc", 1).holds(fixed) and not Cell("bc", 1).holds(varied)
    assert Cell("bc", 1, operator_heights="varied").holds(varied)
    assert fixed.variant_title() == "N = 1, threshold XL"
    assert varied.variant_title() == "N = 1, threshold XL, varied heights"
    assert fixed.variant() != varied.variant()
    segments = PickPlaceTask.variant_title({"n_objects": 1, "operator_style": "pa_segments"})
    assert segments == "N = 1, operator walking PA's segments"
