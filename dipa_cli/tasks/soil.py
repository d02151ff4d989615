"""A heightfield soil model: a bucket cuts soil into its load, carries it, dumps it, and the
surface relaxes toward the angle of repose.

Pure numpy (no mujoco), one ``SoilModel.step`` per control step, vectorised over the grid. Units:
metres, m³ and radians. The surface is a grid of square cells, each with a height over a rigid
base (the ground, a hole's floor); only the soil between the two moves. Every operation moves
soil between cells or between the surface and the bucket's load, so the soil volume plus the
load is conserved to rounding (``total_volume``).

The bucket is reduced to its footprint, a ``length`` × ``width`` rectangle centred under the
bucket point, and its cutting edge, at the bucket's height ``z``. In one step:

1. **Dump**: the load above what the bucket holds at its angle θ (``Bucket.holds``) falls onto
   the footprint's cells, spread evenly.
2. **Cut**: of the soil above the edge in the footprint, the fraction ``cut_fraction(density)``
   goes into the load, scaled down to the room left in the bucket. A full bucket passes through
   the soil without changing it.
3. **Relax**: ``relax_iterations`` passes move soil from each cell to each of its four
   neighbours lower than the repose slope allows, ``RELAX_RATE`` of the excess at a time and
   at most a quarter of the cell's soil to each. Once a pass would move less than
   ``FLOW_TOLERANCE`` anywhere the surface is settled: the pass is not applied, and passes are
   skipped until the next cut or dump.

An *excavation* is counted when the edge leaves the soil after having cut some of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

REFERENCE_DENSITY = 0.65
"""The paper's soil density (65 %); ``cut_fraction`` is 0.3 there."""
RELAX_RATE = 0.2
"""Share of a pair's excess over the repose slope moved per pass: 1/5 levels a lone spike with
its four neighbours in one pass without overshooting."""
FLOW_TOLERANCE = 2e-5
"""A pass whose largest flow is below this (m) leaves the surface as it is and settles it."""
CONTACT_TOLERANCE = 1e-4
"""Soil less than this above the edge (m) is not touched by it."""


def cut_fraction(density: float) -> float:
    """Fraction of the soil above the cutting edge one control step removes.

    A modelling choice standing in for the soil mechanics of the paper's simulator: 0.3 at the
    reference density of 65 %, 0.1 less per 5 % denser (harder) soil, within [0.05, 1].
    """
    return min(max(0.3 - 2.0 * (density - REFERENCE_DENSITY), 0.05), 1.0)


@dataclass(frozen=True)
class Bucket:
    length: float
    """Footprint along X (m)."""
    width: float
    """Footprint along Y (m)."""
    capacity: float
    """Volume held when curled to ``hold_angle`` or more (m³)."""
    hold_angle: float
    """θ (rad) from which the bucket holds its full capacity."""
    empty_angle: float
    """θ (rad) at and below which it holds nothing; linear in between."""

    def holds(self, theta: float) -> float:
        """Volume (m³) the bucket holds at angle ``theta``."""
        share = (theta - self.empty_angle) / (self.hold_angle - self.empty_angle)
        return self.capacity * min(max(share, 0.0), 1.0)


@dataclass(frozen=True)
class SoilGrid:
    """``ny`` × ``nx`` square cells of side ``cell`` (m); (x0, y0) is the grid's lower-left
    corner. Arrays over the grid are indexed [iy, ix]: rows along Y, as MuJoCo stores a
    heightfield (row 0 at the lowest Y)."""

    nx: int
    ny: int
    cell: float
    x0: float
    y0: float

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    @property
    def cell_area(self) -> float:
        return self.cell * self.cell

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(X, Y) of every cell centre, each of shape (ny, nx)."""
        xs = self.x0 + (np.arange(self.nx) + 0.5) * self.cell
        ys = self.y0 + (np.arange(self.ny) + 0.5) * self.cell
        return np.meshgrid(xs, ys)

    def cells_between(self, lo: float, hi: float, axis: str) -> slice:
        """The cells of ``axis`` ("x" or "y") whose centres lie in [lo, hi], clipped to the grid."""
        start, n = (self.x0, self.nx) if axis == "x" else (self.y0, self.ny)
        first = math.ceil((lo - start) / self.cell - 0.5)
        last = math.floor((hi - start) / self.cell - 0.5)
        return slice(max(first, 0), max(min(last + 1, n), 0))


def block_means(values: np.ndarray, blocks: int) -> np.ndarray:
    """(blocks, blocks) means of ``values`` (2-D) over a regular partition into blocks; uneven
    when a side is not a multiple of ``blocks``."""
    rows = np.linspace(0, values.shape[0], blocks + 1).astype(int)
    cols = np.linspace(0, values.shape[1], blocks + 1).astype(int)
    sums = np.add.reduceat(np.add.reduceat(values, rows[:-1], axis=0), cols[:-1], axis=1)
    return sums / np.outer(np.diff(rows), np.diff(cols))


class SoilModel:
    """The soil surface of one episode and the bucket's load; see the module docstring.

    ``base`` (ny, nx) is the rigid floor under the soil (m). ``reset`` sets the surface and the
    density; ``step`` applies one control step of a bucket at (x, y, z, θ).
    """

    def __init__(self, grid: SoilGrid, base: np.ndarray, bucket: Bucket, *, repose_angle: float,
                 relax_iterations: int = 4):
        if base.shape != grid.shape:
            raise ValueError(f"base has shape {base.shape}, the grid {grid.shape}")
        self.grid = grid
        self.base = np.array(base, np.float64)
        self.bucket = bucket
        self.relax_iterations = relax_iterations
        self._max_drop = math.tan(repose_angle) * grid.cell
        self.height = self.base.copy()
        """Surface height of every cell (m), never below ``base``."""
        self.load = 0.0
        """Soil in the bucket (m³)."""
        self.excavations = 0
        self.cut_fraction = cut_fraction(REFERENCE_DENSITY)
        self._in_soil = False
        self._cut_this_pass = 0.0
        self._settled = True
        # Scratch arrays of the relaxation, reused every pass.
        self._flow_x = np.empty((grid.ny, grid.nx - 1))
        self._flow_y = np.empty((grid.ny - 1, grid.nx))
        self._share = np.empty(grid.shape)
        self._neg_share = np.empty(grid.shape)

    def reset(self, surface: np.ndarray, density: float) -> None:
        """A new episode: the surface (raised to the base where below it), an empty bucket."""
        np.maximum(surface, self.base, out=self.height)
        self.load = 0.0
        self.excavations = 0
        self.cut_fraction = cut_fraction(density)
        self._in_soil = False
        self._cut_this_pass = 0.0
        self._settled = False

    def soil_volume(self) -> float:
        """Soil on the grid (m³)."""
        return float((self.height - self.base).sum() * self.grid.cell_area)

    def total_volume(self) -> float:
        """Soil on the grid plus the load (m³): what every step conserves."""
        return self.soil_volume() + self.load

    def footprint(self, x: float, y: float) -> tuple[slice, slice]:
        """(rows, columns) of the cells under a bucket at (x, y)."""
        b, g = self.bucket, self.grid
        return (g.cells_between(y - b.width / 2, y + b.width / 2, "y"),
                g.cells_between(x - b.length / 2, x + b.length / 2, "x"))

    def ahead(self, x: float, y: float) -> tuple[slice, slice]:
        """(rows, columns) of the strip a stroke along −X cuts next: the footprint's rows, the
        cells one footprint length on its −X side (the grid's first column where that strip lies
        beyond the grid)."""
        b, g = self.bucket, self.grid
        rows, _ = self.footprint(x, y)
        columns = g.cells_between(x - 1.5 * b.length, x - 0.5 * b.length, "x")
        return rows, slice(columns.start, max(columns.stop, 1))

    def ahead_height(self, x: float, y: float) -> float:
        """Surface height (m) of the highest cell of ``ahead(x, y)``."""
        return float(self.height[self.ahead(x, y)].max())

    def step(self, x: float, y: float, z: float, theta: float) -> None:
        cells = self.footprint(x, y)
        under = self.height[cells]
        area = self.grid.cell_area
        if under.size:
            spill = self.load - self.bucket.holds(theta)
            if spill > 0:
                under += spill / (under.size * area)
                self.load -= spill
                self._settled = False
            above = under - np.maximum(self.base[cells], z)
            in_soil = bool(above.max() > CONTACT_TOLERANCE)
        else:
            in_soil = False
        if in_soil:
            room = self.bucket.holds(theta) - self.load
            if room > 0:
                cut = np.maximum(above, 0.0) * self.cut_fraction
                volume = cut.sum() * area
                if volume > room:
                    cut *= room / volume
                under -= cut
                gained = cut.sum() * area
                self.load += gained
                self._cut_this_pass += gained
                self._settled = False
        elif self._in_soil:
            if self._cut_this_pass > 0:
                self.excavations += 1
            self._cut_this_pass = 0.0
        self._in_soil = in_soil
        if not self._settled:
            self._relax()

    def _relax(self) -> None:
        h, m = self.height, self._max_drop
        flow_x, flow_y, share, neg_share = self._flow_x, self._flow_y, self._share, self._neg_share
        for _ in range(self.relax_iterations):
            # Flow between neighbours, positive from the first cell of a pair to the second:
            # RELAX_RATE of the height difference beyond the repose slope ...
            np.subtract(h[:, :-1], h[:, 1:], out=flow_x)
            np.subtract(h[:-1, :], h[1:, :], out=flow_y)
            for flow in (flow_x, flow_y):
                flow -= np.minimum(np.maximum(flow, -m), m)
                flow *= RELAX_RATE
            # ... and at most a quarter of the donor's soil to each neighbour, so that no cell
            # gives away more than it has and every flow leaves one cell as it enters the other.
            np.subtract(h, self.base, out=share)
            share *= 0.25
            np.negative(share, out=neg_share)
            np.minimum(flow_x, share[:, :-1], out=flow_x)
            np.maximum(flow_x, neg_share[:, 1:], out=flow_x)
            np.minimum(flow_y, share[:-1, :], out=flow_y)
            np.maximum(flow_y, neg_share[1:, :], out=flow_y)
            if max(flow_x.max(), flow_y.max(), -flow_x.min(), -flow_y.min()) < FLOW_TOLERANCE:
                self._settled = True
                return
            h[:, :-1] -= flow_x
            h[:, 1:] += flow_x
            h[:-1, :] -= flow_y
            h[1:, :] += flow_y
