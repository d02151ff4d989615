"""The paper's claims as comparisons written down before a study runs, and their verdicts
from the study's runs (``intervals``).

Each comparison names its cells — method, task and task variant — and what is compared: the
final iteration's test success (per episode, so runs and episodes are resampled), the test
success after the second iteration, or the level of the last Σ a run estimated (one value per
run). ``docs/results-pick-place.md`` and ``docs/results-soil.md`` list the same comparisons;
they are fixed before the study's results are seen, and never added to or dropped afterwards.

Two cells of one task variant pair when they hold the same run seeds (one run each) and each
seed's test episodes are the same (episode numbers and start seeds): the runs of different
methods then share their common random numbers, and the paired comparison decides, the unpaired
one shown beside it; otherwise the unpaired one decides. A success comparison whose cells are
all at 0 % (every test episode of every run failed) or all at 100 % is untestable (floor or
ceiling): no method could have been told from another there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dipa_cli.report import intervals
from dipa_cli.report.results import RunResult

SUCCESS, EARLY_SUCCESS, SIGMA = "final success", "success after iteration 2", "final Σ (position)"
MIN_RUNS = 5
"""A comparison with a cell of fewer runs gets no verdict: a bootstrap over two or three runs
cannot see how much runs vary."""
TOO_FEW = f"too few runs (< {MIN_RUNS} in a cell)"
UNTESTABLE_FLOOR, UNTESTABLE_CEILING = "untestable (floor)", "untestable (ceiling)"
POSITION_ACTIONS = ("delta.x", "delta.y", "delta.z", "velocity.x", "velocity.y", "velocity.z")
"""Σ is compared on the position actions (pick-and-place's deltas, the soil tasks' bucket velocities):
θ's unit differs, and only PA methods leave it out."""


@dataclass(frozen=True)
class Cell:
    method: str
    """A run label: the method, with its Σ mask when it is not the method's own."""
    n_objects: int | None = None
    """Pick-and-place's variant (with ``threshold`` and ``pace``); None for the soil tasks."""
    threshold: str = "xl"
    pace: str = "paper"
    task: str = "pick_place"
    operator_heights: str = "fixed"
    """Driving by hand, whether the operator's heights varied (``pick_place.OPERATOR_HEIGHTS``)."""

    def holds(self, run: RunResult) -> bool:
        if run.label != self.method or run.task != self.task:
            return False
        return self.task != "pick_place" or (
            run.task_config.get("n_objects") == self.n_objects
            and run.task_config.get("threshold", "xl") == self.threshold
            and run.task_config.get("pace", "paper") == self.pace
            and run.task_config.get("operator_heights", "fixed") == self.operator_heights)

    def __str__(self) -> str:
        if self.task != "pick_place":
            return self.method
        return f"{self.method} N={self.n_objects}" + (f" {self.threshold.upper()}" if self.threshold != "xl" else "")


@dataclass(frozen=True)
class Claim:
    name: str
    paper: str
    """What the paper says, in its words or close to them."""
    quantity: str
    greater: Cell
    lesser: Cell
    greater_low: Cell | None = None
    lesser_low: Cell | None = None
    """With these, the claim is about drops: ``lesser`` loses more from ``lesser → lesser_low``
    than ``greater`` does from ``greater → greater_low``."""

    def cells(self) -> list[Cell]:
        return [c for c in (self.greater, self.lesser, self.greater_low, self.lesser_low) if c is not None]

    def statement(self) -> str:
        if self.greater_low is None:
            return f"{self.quantity}: {self.greater} > {self.lesser}"
        return (f"{self.quantity} drop: {self.lesser} → {self.lesser_low} larger than "
                f"{self.greater} → {self.greater_low}")


PICK_PLACE_CLAIMS = (
    Claim("DIPA > DIPA(-) at N = 3", "DIPA stays high at N = 3 where DIPA(-) fails through wrong mode switches",
          SUCCESS, Cell("dipa", 3), Cell("dipa-minus", 3)),
    Claim("DIPA > BCPA at N = 3", "DIPA stays high at N = 3 where BCPA fails through wrong mode switches",
          SUCCESS, Cell("dipa", 3), Cell("bcpa", 3)),
    Claim("BCPA: X_L > X_S at N = 2", "the performance of BCPA significantly deteriorated with X_M and X_S",
          SUCCESS, Cell("bcpa", 2), Cell("bcpa", 2, "xs")),
    Claim("X_S hurts BCPA more than DIPA at N = 2", "DIPA and DIPA(-) experienced less performance degradation",
          SUCCESS, Cell("dipa", 2), Cell("bcpa", 2), Cell("dipa", 2, "xs"), Cell("bcpa", 2, "xs")),
    Claim("DART > BC at N = 1", "DART performs better than BC", SUCCESS, Cell("dart", 1), Cell("bc", 1)),
    Claim("Σ: DART > DIPA at N = 3", "DART: a prominent disturbance level with slow convergence; DIPA: reasonable",
          SIGMA, Cell("dart", 3), Cell("dipa", 3)),
    Claim("Σ: DIPA > DIPA(-) at N = 3", "DIPA(-) and S-DIPA(-) underestimated the disturbance level",
          SIGMA, Cell("dipa", 3), Cell("dipa-minus", 3)),
    Claim("Σ: DIPA(-) > S-DIPA(-) at N = 3", "S-DIPA(-) resulted in a further smaller disturbance level than DIPA(-)",
          SIGMA, Cell("dipa-minus", 3), Cell("s-dipa-minus", 3)),
    Claim("Σ: DART > DIPA at N = 1", "as at N = 3 (Fig. 3(f) does not name N)",
          SIGMA, Cell("dart", 1), Cell("dipa", 1)),
    Claim("Σ: DIPA > DIPA(-) at N = 1", "as at N = 3", SIGMA, Cell("dipa", 1), Cell("dipa-minus", 1)),
)


def _task_claims(task: str, rows) -> tuple[Claim, ...]:
    """Claims of a task without variants: (name, paper, quantity, greater method, lesser method) rows."""
    return tuple(Claim(name, paper, quantity, Cell(greater, task=task), Cell(lesser, task=task))
                 for name, paper, quantity, greater, lesser in rows)


SOIL_FLATTEN_CLAIMS = _task_claims("soil_flatten", (
    ("DIPA > BCPA", "BC and BCPA showed a significant performance degradation", SUCCESS, "dipa", "bcpa"),
    ("DIPA > BC", "BC and BCPA showed a significant performance degradation", SUCCESS, "dipa", "bc"),
    ("DIPA > DART", "DART also fails the task", SUCCESS, "dipa", "dart"),
    ("DIPA > DIPA(-) after iteration 2", "DIPA: faster performance convergence than DIPA(-); "
     "rapid improvement at the second iteration", EARLY_SUCCESS, "dipa", "dipa-minus"),
    ("Σ: DART > DIPA", "DART maintains a high disturbance level; DIPA's converges", SIGMA, "dart", "dipa"),
    ("Σ: DIPA > DIPA(-)", "DIPA(-) immediately shows a low disturbance level", SIGMA, "dipa", "dipa-minus"),
))

SOIL_FILL_CLAIMS = _task_claims("soil_fill", (
    ("DIPA > DIPA(-)", "our proposed method achieved the best performance (TABLE III)", SUCCESS, "dipa", "dipa-minus"),
    ("DIPA > BCPA", "our proposed method achieved the best performance (TABLE III)", SUCCESS, "dipa", "bcpa"),
    ("DIPA > DART", "our proposed method achieved the best performance (TABLE III)", SUCCESS, "dipa", "dart"),
    ("Σ: DART > DIPA", "as in soil-pile flattening (Fig. 5(b))", SIGMA, "dart", "dipa"),
    ("Σ: DIPA > DIPA(-)", "as in soil-pile flattening (Fig. 5(b))", SIGMA, "dipa", "dipa-minus"),
))

CLAIMS_BY_TASK = {"pick_place": PICK_PLACE_CLAIMS, "soil_flatten": SOIL_FLATTEN_CLAIMS, "soil_fill": SOIL_FILL_CLAIMS}
RESULTS_DOC = {"pick_place": "docs/results-pick-place.md", "soil_flatten": "docs/results-soil.md",
               "soil_fill": "docs/results-soil.md"}


QUANTITIES = (SUCCESS, EARLY_SUCCESS, SIGMA)
_CELL_KEYS = {"method": str, "n_objects": int, "threshold": str, "pace": str, "task": str, "operator_heights": str}
_MAX_COMPARISONS, _MAX_TEXT = 100, 500


def _cell_from_record(record, where: str) -> Cell:
    if not isinstance(record, dict) or not isinstance(record.get("method"), str):
        raise ValueError(f"{where} must be an object with a \"method\" (a run label such as \"dipa (own-previous)\")")
    unknown = sorted(set(record) - set(_CELL_KEYS))
    if unknown:
        raise ValueError(f"{where} has an unknown key {unknown[0]!r}; cells take {', '.join(_CELL_KEYS)}")
    for key, value in record.items():
        kind = _CELL_KEYS[key]
        if type(value) is not kind or (kind is str and not 0 < len(value) <= _MAX_TEXT):
            raise ValueError(f"{where}.{key} must be a {'whole number' if kind is int else 'short string'}")
    return Cell(**record)


def claims_from_record(records) -> tuple[Claim, ...]:
    """The comparisons a pre-registered protocol lists (``loop.run.read_preregistration``): each
    ``{"name", "paper", "quantity", "greater", "lesser"}`` and, for a claim about drops,
    ``"greater_low"`` and ``"lesser_low"``; a cell is ``{"method": run label, "n_objects", "threshold",
    "pace", "task", "operator_heights"}`` (``Cell``'s fields). Raises ValueError naming the first thing wrong."""
    if not isinstance(records, list) or not 0 < len(records) <= _MAX_COMPARISONS:
        raise ValueError(f"\"comparisons\" must be a list of 1 to {_MAX_COMPARISONS} comparisons")
    out = []
    for number, record in enumerate(records, 1):
        where = f"comparison {number}"
        if not isinstance(record, dict):
            raise ValueError(f"{where} must be an object")
        for key in ("name", "paper"):
            if not (isinstance(record.get(key), str) and 0 < len(record[key]) <= _MAX_TEXT):
                raise ValueError(f"{where} needs a {key!r} (a string of at most {_MAX_TEXT} characters)")
        if record.get("quantity") not in QUANTITIES:
            raise ValueError(f"{where}: quantity must be one of {', '.join(map(repr, QUANTITIES))}")
        unknown = sorted(set(record) - {"name", "paper", "quantity", "greater", "lesser", "greater_low", "lesser_low"})
        if unknown:
            raise ValueError(f"{where} has an unknown key {unknown[0]!r}")
        if ("greater_low" in record) != ("lesser_low" in record):
            raise ValueError(f"{where}: a claim about drops names both greater_low and lesser_low")
        keys = ("greater", "lesser") + (("greater_low", "lesser_low") if "greater_low" in record else ())
        cells = {key: _cell_from_record(record.get(key), f"{where}.{key}") for key in keys}
        out.append(Claim(record["name"], record["paper"], record["quantity"], **cells))
    return tuple(out)


def _episode_outcomes(metrics: dict) -> tuple[list[float], list]:
    """A evaluation's per-episode outcomes (1 success, 0 failure) and which test episode each
    is (its number and start seed)."""
    rows = metrics["per_episode"]
    return [float(e["success"]) for e in rows], [(e.get("episode"), e.get("env_seed")) for e in rows]


def final_outcomes(run: RunResult) -> tuple[list[float], list] | None:
    final = run.final_evaluation()
    return None if final is None else _episode_outcomes(final[1])


def early_outcomes(run: RunResult) -> tuple[list[float], list] | None:
    found = [m for m in run.evaluations_with() if m["iteration"] == 2 and m["per_episode"]]
    return _episode_outcomes(found[-1]) if found else None


def final_successes(run: RunResult) -> list[float] | None:
    """The final iteration's per-episode test outcomes (1 success, 0 failure), or None."""
    found = final_outcomes(run)
    return None if found is None else found[0]


def early_successes(run: RunResult) -> list[float] | None:
    """The per-episode test outcomes of the policies trained after iteration 2, or None."""
    return run.outcomes_by_iteration().get(2)


def final_sigma_level(run: RunResult) -> list[float] | None:
    """The sum over the position deltas of the last Σ the run estimated, as a one-value list."""
    estimates = [e for e in run.sigma_history if e["provenance"].get("source") == "estimate"]
    if not estimates:
        return None
    last = max(estimates, key=lambda e: e["iteration"])
    sigma = np.asarray(last["sigma"], np.float64)
    diag = np.diag(sigma) if sigma.ndim == 2 else sigma
    picked = [i for i, n in enumerate(run.action_names) if n in POSITION_ACTIONS] or list(range(len(diag)))
    return [float(diag[picked].sum())]


def _sigma_outcome(run: RunResult) -> tuple[list[float], list] | None:
    level = final_sigma_level(run)
    return None if level is None else (level, [None])


READERS = {SUCCESS: final_outcomes, EARLY_SUCCESS: early_outcomes, SIGMA: _sigma_outcome}


@dataclass(frozen=True)
class CellRuns:
    """A cell's runs as a comparison reads them."""

    seeds: list[int | None]
    values: list[list[float]]
    episodes: list[list]
    """Per run, which test episode each value is (None for a value per run)."""


def cell_runs(runs: list[RunResult], cell: Cell, quantity: str) -> CellRuns:
    found = [(r.seed, *read) for r in runs if cell.holds(r) and (read := READERS[quantity](r)) is not None]
    return CellRuns([f[0] for f in found], [f[1] for f in found], [f[2] for f in found])


def paired_by_seed(a: CellRuns, b: CellRuns) -> tuple[list[list[float]], list[list[float]]] | None:
    """A's and B's values in the order of their common seeds when the cells pair (module
    docstring), else None."""
    if None in a.seeds or len(set(a.seeds)) != len(a.seeds) or sorted(a.seeds) != sorted(b.seeds):
        return None
    order_b = {seed: i for i, seed in enumerate(b.seeds)}
    pairs = [(i, order_b[seed]) for i, seed in enumerate(a.seeds)]
    if any(a.episodes[i] != b.episodes[j] for i, j in pairs):
        return None
    return [a.values[i] for i, _ in pairs], [b.values[j] for _, j in pairs]


def _same_variant(a: Cell, b: Cell) -> bool:
    return (a.task, a.n_objects, a.threshold, a.pace) == (b.task, b.n_objects, b.threshold, b.pace)


@dataclass(frozen=True)
class Verdict:
    claim: Claim
    cells: dict[str, intervals.Interval]
    """Cell (as text) → its interval."""
    comparison: intervals.Comparison | None
    """None when a cell has no runs: the study did not measure the claim."""

    @property
    def verdict(self) -> str:
        if self.comparison is None:
            return "not measured"
        if self.claim.quantity != SIGMA:
            means = {iv.mean for iv in self.cells.values()}
            if means == {0.0}:
                return UNTESTABLE_FLOOR
            if means == {1.0}:
                return UNTESTABLE_CEILING
        if min(iv.runs for iv in self.cells.values()) < MIN_RUNS:
            return TOO_FEW
        return self.comparison.verdict


def decide(runs: list[RunResult], claims=None, *, seed: int = 0) -> list[Verdict]:
    """Every claim's verdict; without ``claims``, those of the runs' task (none for a task the
    paper makes no claims about)."""
    if claims is None:
        claims = CLAIMS_BY_TASK.get(runs[0].task, ()) if runs else ()
    out = []
    for claim in claims:
        cells = claim.cells()
        found = {str(c): cell_runs(runs, c, claim.quantity) for c in cells}
        measured = {name: intervals.interval(f.values, seed=seed) for name, f in found.items() if f.values}
        if len(measured) < len(cells):
            out.append(Verdict(claim, measured, None))
            continue
        v = [found[str(c)] for c in cells]
        if claim.greater_low is None:
            pairs = paired_by_seed(v[0], v[1]) if _same_variant(*cells) else None
            comparison = (intervals.compare_paired(*pairs, seed=seed) if pairs else
                          intervals.compare(v[0].values, v[1].values, seed=seed))
        else:
            high, low = paired_by_seed(v[0], v[1]), paired_by_seed(v[2], v[3])
            if high and low and _same_variant(cells[0], cells[1]) and _same_variant(cells[2], cells[3]):
                comparison = intervals.compare_drops(high[0], low[0], high[1], low[1], seed=seed, paired=True)
            else:
                comparison = intervals.compare_drops(v[0].values, v[2].values, v[1].values, v[3].values, seed=seed)
        out.append(Verdict(claim, measured, comparison))
    return out


def verdict_rows(verdicts: list[Verdict]) -> list[list[str]]:
    """One row a claim: the claim, each cell's mean and interval, the difference (paired, the
    paired one, which decides, then the unpaired one), the verdict."""
    rows = []
    for v in verdicts:
        scale, digits, unit = (1, 3, "") if v.claim.quantity == SIGMA else (100, 0, " %")
        cells = "; ".join(f"{name}: {iv.format(scale, digits, unit)}" for name, iv in v.cells.items()) or "-"
        c = v.comparison
        diff = "-" if c is None else c.difference.format(scale, digits, unit)
        if c is not None and c.paired:
            diff = f"paired: {diff}; unpaired: {c.unpaired.difference.format(scale, digits, unit)}"
        rows.append([v.claim.name, v.claim.statement(), cells, diff, v.verdict])
    return rows


VERDICT_HEADER = ["claim", "compared", "cells: mean [95 % interval] (runs)",
                  "difference [95 % interval] (paired: seeds)", "verdict"]
