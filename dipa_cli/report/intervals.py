"""Confidence intervals for a study's cells and the verdicts of its comparisons.

A cell is several runs (seeds of Alg. 1) of one method on one task variant; each run has its
test episodes. Success is uncertain twice over — which runs the seeds happened to give, and
which test episodes each run happened to meet — so the bootstrap resamples both: runs with
replacement, then the episodes within each drawn run (a hierarchical, or two-stage, bootstrap;
each run weighs the same, as in the mean over runs that the tables show). A quantity measured
once per run (a Σ) resamples runs only.

A comparison "A > B" is decided by the 95 % interval of mean(A) − mean(B), A and B resampled
independently: **held** when the whole interval is above 0, **not held** when it is below 0
(the reverse is resolved), **unresolved** when it contains 0.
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
    and its percentile bootstrap interval."""
    values = _as_runs(runs)
    draws = bootstrap_means(values, replicates=replicates, rng=np.random.default_rng(seed))
    low, high = _percentiles(draws, level)
    return Interval(float(np.mean([v.mean() for v in values])), low, high, len(values),
                    int(sum(len(v) for v in values)))


@dataclass(frozen=True)
class Comparison:
    difference: Interval
    """mean(A) − mean(B) and its interval."""
    verdict: str


def compare(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], *, level: float = LEVEL,
            replicates: int = REPLICATES, seed: int = 0) -> Comparison:
    """The claim "A > B" decided by the interval of mean(A) − mean(B) (module docstring)."""
    rng = np.random.default_rng(seed)
    a, b = _as_runs(a), _as_runs(b)
    draws = bootstrap_means(a, replicates=replicates, rng=rng) - bootstrap_means(b, replicates=replicates, rng=rng)
    low, high = _percentiles(draws, level)
    mean = float(np.mean([v.mean() for v in a]) - np.mean([v.mean() for v in b]))
    verdict = HELD if low > 0 else NOT_HELD if high < 0 else UNRESOLVED
    return Comparison(Interval(mean, low, high, min(len(a), len(b)),
                               int(sum(map(len, a)) + sum(map(len, b)))), verdict)


def compare_drops(a_high: Sequence[Sequence[float]], a_low: Sequence[Sequence[float]],
                  b_high: Sequence[Sequence[float]], b_low: Sequence[Sequence[float]], *,
                  level: float = LEVEL, replicates: int = REPLICATES, seed: int = 0) -> Comparison:
    """The claim "A loses less than B from one condition to another":
    (mean(a_high) − mean(a_low)) < (mean(b_high) − mean(b_low)), i.e. B's drop minus A's drop > 0."""
    rng = np.random.default_rng(seed)
    groups = [_as_runs(g) for g in (a_high, a_low, b_high, b_low)]
    d = [bootstrap_means(g, replicates=replicates, rng=rng) for g in groups]
    draws = (d[2] - d[3]) - (d[0] - d[1])
    low, high = _percentiles(draws, level)
    m = [np.mean([v.mean() for v in g]) for g in groups]
    verdict = HELD if low > 0 else NOT_HELD if high < 0 else UNRESOLVED
    return Comparison(Interval(float((m[2] - m[3]) - (m[0] - m[1])), low, high,
                               min(len(g) for g in groups), int(sum(sum(map(len, g)) for g in groups))),
                      verdict)
