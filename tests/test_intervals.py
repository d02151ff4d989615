"""Bootstrap intervals over runs and episodes, and the verdicts of comparisons."""

import numpy as np
import pytest

from dipa_cli.report.intervals import HELD, NOT_HELD, UNRESOLVED, compare, compare_drops, interval


def test_a_run_that_always_succeeds_has_a_point_interval():
    iv = interval([[1.0] * 30])
    assert (iv.mean, iv.low, iv.high, iv.runs, iv.episodes) == (1.0, 1.0, 1.0, 1, 30)


def test_runs_are_resampled_not_only_episodes():
    """Two runs, one always failing and one always succeeding: resampling episodes alone would
    give the point 0.5; resampling runs gives {0, 0.5, 1} with probabilities 1/4, 1/2, 1/4."""
    iv = interval([[0.0] * 30, [1.0] * 30])
    assert iv.mean == 0.5 and iv.low == 0.0 and iv.high == 1.0


def test_episodes_within_a_run_are_resampled():
    iv = interval([[0.0, 1.0] * 15])  # one run: only the episodes vary
    assert iv.mean == 0.5
    se = np.sqrt(0.25 / 30)
    assert iv.low == pytest.approx(0.5 - 1.96 * se, abs=0.04) and iv.high == pytest.approx(0.5 + 1.96 * se, abs=0.04)


def test_same_seed_same_interval():
    runs = [np.random.default_rng(i).random(30) < 0.6 for i in range(10)]
    assert interval(runs, seed=3) == interval(runs, seed=3)


def test_coverage_of_the_population_mean():
    """Simulated studies (10 runs whose success rates vary around 0.6, 30 Bernoulli test episodes
    each): the 95 % interval holds the population mean in about 95 % of them."""
    rng = np.random.default_rng(0)
    covered, studies = 0, 120
    for s in range(studies):
        rates = rng.beta(6, 4, size=10)  # population mean 0.6
        runs = [rng.random(30) < p for p in rates]
        iv = interval(runs, replicates=2000, seed=s)
        covered += iv.low <= 0.6 <= iv.high
    assert 0.85 <= covered / studies <= 1.0


def test_verdicts():
    good = [[1.0] * 28 + [0.0] * 2 for _ in range(10)]
    bad = [[1.0] * 5 + [0.0] * 25 for _ in range(10)]
    assert compare(good, bad).verdict == HELD
    assert compare(bad, good).verdict == NOT_HELD
    assert compare(good, good).verdict == UNRESOLVED
    c = compare(good, bad)
    assert c.difference.mean == pytest.approx(28 / 30 - 5 / 30)
    assert c.difference.low < c.difference.mean < c.difference.high


def test_noisy_cells_of_three_runs_stay_unresolved():
    rng = np.random.default_rng(1)
    a = [rng.random(10) < p for p in (0.9, 0.2, 0.7)]
    b = [rng.random(10) < p for p in (0.5, 0.8, 0.3)]
    assert compare(a, b).verdict == UNRESOLVED


def test_drop_comparison():
    high = [[1.0] * 30 for _ in range(6)]
    a_low = [[1.0] * 27 + [0.0] * 3 for _ in range(6)]   # A drops 10 points
    b_low = [[1.0] * 12 + [0.0] * 18 for _ in range(6)]  # B drops 60 points
    c = compare_drops(high, a_low, high, b_low)
    assert c.verdict == HELD and c.difference.mean == pytest.approx(0.5)
    assert compare_drops(high, b_low, high, a_low).verdict == NOT_HELD


def test_empty_runs_are_refused():
    with pytest.raises(ValueError):
        interval([[1.0], []])
