"""Bootstrap intervals over runs and episodes, and the verdicts of comparisons."""

import numpy as np
import pytest

from dipa_cli.report.intervals import (
    HELD,
    NOT_HELD,
    UNRESOLVED,
    bootstrap_means,
    compare,
    compare_drops,
    compare_paired,
    interval,
)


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


def _coverage(sigma: float, method, studies: int = 800, n: int = 10) -> float:
    """The share of simulated studies — ``n`` log-normal run values each, as Σ levels are
    (positive, skewed) — whose 95 % interval holds the population mean."""
    rng = np.random.default_rng(7)
    mean = np.exp(sigma ** 2 / 2)
    covered = 0
    for s in range(studies):
        low, high = method(rng.lognormal(0.0, sigma, size=n), s)
        covered += low <= mean <= high
    return covered / studies


def _percentile_bootstrap(values, seed):
    """The interval Σ cells had before: the percentile bootstrap of the run values."""
    draws = bootstrap_means([[v] for v in values], replicates=1000, rng=np.random.default_rng(seed))
    return tuple(np.percentile(draws, [2.5, 97.5]))


def _run_level_interval(values, seed):
    iv = interval([[v] for v in values], replicates=1000, seed=seed)
    return iv.low, iv.high


@pytest.mark.parametrize("sigma, studies", [(0.25, 1000), (0.5, 3000)])
def test_intervals_of_ten_run_values_cover_95_percent(sigma, studies):
    """Ten log-normal run values — σ = 0.25, a spread of about 25 %; σ = 0.5, about 50 % and
    skewed, as the studies' DART Σ cells — the run-level interval holds the mean in ≥ 93 % of
    the simulated studies (its coverage is about 94.7 % and 93.5 %; a standard error of 0.7 and
    0.45 points here), where the percentile bootstrap of the same values holds it in fewer than
    91 % (about 88 %)."""
    assert _coverage(sigma, _run_level_interval, studies) >= 0.93
    assert _coverage(sigma, _percentile_bootstrap, 500) < 0.91


def test_the_run_level_difference_interval_covers_95_percent():
    """Two cells of ten log-normal run values with different means: the interval of the
    difference of their means holds the true difference in ≥ 93 % of simulated studies."""
    rng = np.random.default_rng(11)
    truth = np.exp(0.25 ** 2 / 2) * (1.5 - 1.0)
    covered, studies = 0, 600
    for s in range(studies):
        a, b = 1.5 * rng.lognormal(0, 0.25, 10), rng.lognormal(0, 0.25, 10)
        d = compare([[v] for v in a], [[v] for v in b], replicates=1000, seed=s).difference
        covered += d.low <= truth <= d.high
    assert covered / studies >= 0.93


def test_constant_run_values_give_a_point():
    iv = interval([[0.5]] * 10)
    assert (iv.mean, iv.low, iv.high) == (0.5, 0.5, 0.5)
    assert compare([[2.0]] * 10, [[1.0]] * 10).verdict == HELD


def test_pairing_by_seed_decides_where_seeds_vary_more_than_methods():
    """Ten seeds whose success rates range from 10 % to 100 %; under A every seed succeeds on
    3 of its 30 test episodes more than under B, on the same test episodes. Unpaired, the
    difference drowns in the seeds' spread; paired per seed it is 10 points in every seed."""
    rng = np.random.default_rng(0)
    b, a = [], []
    for rate in np.linspace(0.1, 0.9, 10):
        outcomes = (rng.random(30) < rate).astype(float)
        failures = np.flatnonzero(outcomes == 0)
        better = outcomes.copy()
        better[failures[:3]] = 1.0
        b.append(outcomes)
        a.append(better)
    paired = compare_paired(a, b)
    assert paired.paired and paired.difference.mean == pytest.approx(0.1)
    assert paired.difference.low > 0 and paired.verdict == HELD
    assert paired.unpaired.difference.low < 0 < paired.unpaired.difference.high
    assert paired.unpaired.verdict == UNRESOLVED and compare(a, b).verdict == UNRESOLVED
    assert paired.difference.runs == 10


def test_paired_run_values_are_compared_per_seed():
    """Σ levels of ten seeds spread over a factor of 3, A 5 % above B in each seed."""
    b = np.linspace(1.0, 3.0, 10)
    a = b * 1.05
    assert compare_paired([[v] for v in a], [[v] for v in b]).verdict == HELD
    assert compare([[v] for v in a], [[v] for v in b]).verdict == UNRESOLVED


def test_paired_cells_need_the_same_seeds_and_episodes():
    with pytest.raises(ValueError):
        compare_paired([[1.0, 0.0]] * 3, [[1.0, 0.0]] * 2)
    with pytest.raises(ValueError):
        compare_paired([[1.0, 0.0]] * 3, [[1.0]] * 3)


def test_paired_drop_comparison():
    """Within each condition A and B pair by seed; seeds vary, the drops do not."""
    rates = np.linspace(0.3, 1.0, 8)

    def runs(drop):
        return [np.r_[np.ones(k), np.zeros(30 - k)] for k in (int(30 * max(r - drop, 0)) for r in rates)]

    a_high, a_low, b_high, b_low = runs(0.0), runs(0.0), runs(0.0), runs(0.2)
    c = compare_drops(a_high, a_low, b_high, b_low, paired=True)
    assert c.paired and c.verdict == HELD and c.unpaired.verdict == UNRESOLVED
