"""Confidence intervals for a study's cells and the verdicts of its comparisons.

A cell is several runs (seeds of Alg. 1) of one method on one task variant; each run has its
test episodes. Success is uncertain twice over — which runs the seeds happened to give, and
which test episodes each run happened to meet — so the bootstrap resamples both: runs with
replacement, then the episodes within each drawn run (a hierarchical, or two-stage, bootstrap;
each run weighs the same, as in the mean over runs that the tables show; percentile interval).

A quantity measured once per run (a Σ) resamples runs only, by a symmetric studentized
bootstrap (``studentized_interval``): the percentile bootstrap of ten run values covers about
88–90 % where it claims 95 % (too narrow by the factor t₉/z and by √((n−1)/n)), and BCa, which
keeps that width, no better; the bootstrap-t covers 95 % for ten near-normal values and ≥ 93 %
for ten log-normal ones up to σ = 0.5 (a spread of about 50 %, the widest Σ cells of the studies;
about 91 % at σ = 0.75); ``tests/test_intervals.py`` simulates it.

A comparison "A > B" is decided by the 95 % interval of mean(A) − mean(B): **held** when the
whole interval is above 0, **not held** when it is below 0 (the reverse is resolved),
**unresolved** when it contains 0. Unpaired (``compare``), A and B are resampled independently.
Paired (``compare_paired``: the cells share run seeds — common random numbers — and each seed's
test episodes start from the same states), the interval is that of the mean per-seed
difference: seeds resampled, then the episodes within each seed, an episode's outcomes under A
and under B together (one value per run: the per-seed differences, by the bootstrap-t).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

LEVEL = 0.95
REPLICATES = 10_000
HELD, NOT_HELD, UNRESOLVED = "held", "not held", "unresolved"


@dataclass(frozen=True)
class Interval:
    mean: float
    """Mean over runs of each run's mean."""
    low: float
    high: float
    runs: int
    episodes: int
    """Test episodes in all runs together (runs, for a per-run quantity)."""

    def format(self, scale: float = 1.0, digits: int = 0, unit: str = "") -> str:
        f = f"{{:.{digits}f}}"
        return (f"{f.format(self.mean * scale)}{unit} [{f.format(self.low * scale)}, "
                f"{f.format(self.high * scale)}] (n = {self.runs})")


def _as_runs(runs: Sequence[Sequence[float]]) -> list[np.ndarray]:
    out = [np.asarray(r, np.float64).reshape(-1) for r in runs]
    if not out or any(len(r) == 0 for r in out):
        raise ValueError("every run needs at least one value")
    return out


def _one_value_each(runs: list[np.ndarray]) -> bool:
    return all(len(r) == 1 for r in runs)


def studentized_interval(samples: Sequence[np.ndarray], *, level: float = LEVEL, replicates: int = REPLICATES,
                         rng: np.random.Generator) -> tuple[float, float]:
    """The symmetric bootstrap-t interval of mean(samples[0]) − mean(samples[1]) (of
    mean(samples[0]) with one sample), each sample resampled independently, its standard error
    the unpooled (Welch) one: d ± q·se for q the ``level`` quantile of |d* − d| / se*. (The
    equal-tailed one covers about 1.5 points less for two cells of ten values, 1.5 more for one
    strongly skewed cell.) A sample of one value, or all of them constant, gives the point;
    replicates whose se* is 0 (every drawn value the same) are left out."""
    samples = [np.asarray(x, np.float64) for x in samples]
    signs = (1.0, -1.0)[:len(samples)]
    estimate = sum(sign * x.mean() for sign, x in zip(signs, samples))
    if any(len(x) < 2 for x in samples):
        return float(estimate), float(estimate)
    se = np.sqrt(sum(x.var(ddof=1) / len(x) for x in samples))
    if se == 0:
        return float(estimate), float(estimate)
    drawn_mean, drawn_var = np.zeros(replicates), np.zeros(replicates)
    for sign, x in zip(signs, samples):
        drawn = x[rng.integers(len(x), size=(replicates, len(x)))]
        drawn_mean += sign * drawn.mean(axis=1)
        drawn_var += drawn.var(axis=1, ddof=1) / len(x)
    usable = drawn_var > 0
    q = np.percentile(np.abs(drawn_mean[usable] - estimate) / np.sqrt(drawn_var[usable]), level * 100)
    return float(estimate - q * se), float(estimate + q * se)


def bootstrap_means(runs: Sequence[Sequence[float]], *, replicates: int = REPLICATES,
                    rng: np.random.Generator) -> np.ndarray:
    """``replicates`` bootstrap draws of the mean over runs: runs resampled with replacement,
    then each drawn run's values resampled with replacement (independently each time it is drawn)."""
    values = _as_runs(runs)
    lengths = np.array([len(v) for v in values])
    padded = np.zeros((len(values), lengths.max()))
    for i, v in enumerate(values):
        padded[i, :len(v)] = v
    n_runs, width = len(values), lengths.max()
    total = np.zeros(replicates)
    for _ in range(n_runs):  # one slot of the resampled set of runs at a time: memory B × width
        run = rng.integers(n_runs, size=replicates)
        n = lengths[run]
        picks = (rng.random((replicates, width)) * n[:, None]).astype(np.int64)
        drawn = padded[run[:, None], picks]
        drawn[np.arange(width)[None, :] >= n[:, None]] = 0.0
        total += drawn.sum(axis=1) / n
    return total / n_runs


def _percentiles(draws: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(draws, [tail, 100 - tail])
    return float(low), float(high)


def interval(runs: Sequence[Sequence[float]], *, level: float = LEVEL, replicates: int = REPLICATES,
             seed: int = 0) -> Interval:
    """The mean over runs of ``runs`` (each a run's per-episode values, or one value per run)
    and its interval: the two-stage percentile bootstrap, or with one value per run the
    bootstrap-t (module docstring)."""
    values = _as_runs(runs)
    rng = np.random.default_rng(seed)
    if _one_value_each(values):
        low, high = studentized_interval([np.concatenate(values)], level=level, replicates=replicates, rng=rng)
    else:
        low, high = _percentiles(bootstrap_means(values, replicates=replicates, rng=rng), level)
    return Interval(float(np.mean([v.mean() for v in values])), low, high, len(values),
                    int(sum(len(v) for v in values)))


@dataclass(frozen=True)
class Comparison:
    difference: Interval
    """mean(A) − mean(B) and its interval (paired: the mean per-seed difference; ``runs`` the seeds)."""
    verdict: str
    paired: bool = False
    unpaired: Comparison | None = None
    """Beside a paired comparison, the unpaired one of the same runs (it does not decide)."""


def _verdict(low: float, high: float) -> str:
    return HELD if low > 0 else NOT_HELD if high < 0 else UNRESOLVED


def compare(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], *, level: float = LEVEL,
            replicates: int = REPLICATES, seed: int = 0) -> Comparison:
    """The claim "A > B" decided by the interval of mean(A) − mean(B), A and B resampled
    independently (module docstring)."""
    rng = np.random.default_rng(seed)
    a, b = _as_runs(a), _as_runs(b)
    if _one_value_each(a) and _one_value_each(b):
        low, high = studentized_interval([np.concatenate(a), np.concatenate(b)], level=level,
                                         replicates=replicates, rng=rng)
    else:
        draws = bootstrap_means(a, replicates=replicates, rng=rng) - bootstrap_means(b, replicates=replicates, rng=rng)
        low, high = _percentiles(draws, level)
    mean = float(np.mean([v.mean() for v in a]) - np.mean([v.mean() for v in b]))
    return Comparison(Interval(mean, low, high, min(len(a), len(b)),
                               int(sum(map(len, a)) + sum(map(len, b)))), _verdict(low, high))


def paired_differences(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> list[np.ndarray]:
    """Per seed, A's values minus B's: ``a[i]`` and ``b[i]`` are one seed's runs, their j-th
    values the same test episode (or each the run's one value)."""
    a, b = _as_runs(a), _as_runs(b)
    if len(a) != len(b) or any(len(x) != len(y) for x, y in zip(a, b)):
        raise ValueError("paired cells need the same seeds and, per seed, the same test episodes")
    return [x - y for x, y in zip(a, b)]


def compare_paired(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], *, level: float = LEVEL,
                   replicates: int = REPLICATES, seed: int = 0) -> Comparison:
    """The claim "A > B" decided by the interval of the mean per-seed difference (``a[i]`` and
    ``b[i]`` share a run seed and test episodes), with the unpaired comparison beside it."""
    difference = interval(paired_differences(a, b), level=level, replicates=replicates, seed=seed)
    return Comparison(difference, _verdict(difference.low, difference.high), paired=True,
                      unpaired=compare(a, b, level=level, replicates=replicates, seed=seed))


def compare_drops(a_high: Sequence[Sequence[float]], a_low: Sequence[Sequence[float]],
                  b_high: Sequence[Sequence[float]], b_low: Sequence[Sequence[float]], *,
                  level: float = LEVEL, replicates: int = REPLICATES, seed: int = 0,
                  paired: bool = False) -> Comparison:
    """The claim "A loses less than B from one condition to another":
    (mean(a_high) − mean(a_low)) < (mean(b_high) − mean(b_low)), i.e. B's drop minus A's drop > 0.
    ``paired``: A and B pair within each condition (``compare_paired``), so the claim is that
    B − A per seed is larger in the high condition than in the low one, the two conditions
    resampled independently; the unpaired comparison is beside it."""
    if paired:
        high, low = paired_differences(b_high, a_high), paired_differences(b_low, a_low)
        c = compare(high, low, level=level, replicates=replicates, seed=seed)
        return Comparison(c.difference, c.verdict, paired=True,
                          unpaired=compare_drops(a_high, a_low, b_high, b_low, level=level, replicates=replicates,
                                                 seed=seed))
    rng = np.random.default_rng(seed)
    groups = [_as_runs(g) for g in (a_high, a_low, b_high, b_low)]
    d = [bootstrap_means(g, replicates=replicates, rng=rng) for g in groups]
    draws = (d[2] - d[3]) - (d[0] - d[1])
    low, high = _percentiles(draws, level)
    m = [np.mean([v.mean() for v in g]) for g in groups]
    return Comparison(Interval(float((m[2] - m[3]) - (m[0] - m[1])), low, high,
                               min(len(g) for g in groups), int(sum(sum(map(len, g)) for g in groups))),
                      _verdict(low, high))
