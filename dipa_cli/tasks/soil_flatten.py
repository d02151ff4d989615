"""Soil-pile flattening (paper: "Soil-pile-flattening simulation", there in CM Labs Vortex).

An excavator bucket levels a conical soil pile by carrying its top into a hole in front of it
(+X). With partial automation mode 0 "excavate" is manual (dig at the pile's highest point)
and mode 1 "dump" is automatic, the paper's (Ẋ, Ẏ, Ż, θ̇) = (0.6 m/s, 0, 1.0 m/s, −0.1 rad/s);
cycle 0→1→0. The bucket's forward reach ends over the hole (X ≤ 0.8 m), and the bucket holds
its load until θ falls below 0: from the carry angle θ = 0.25 the open-loop dump has 2.5 s to
arrive, enough from anywhere on the pile, before the soil falls out (over θ ∈ [−0.05, 0]).

Units and the soil model: ``soil_env`` and ``soil``. The task class is pure description; the
env builds the MuJoCo scene when constructed.
"""

from __future__ import annotations

import math

import numpy as np

from dipa_cli.tasks.base import Mode
from dipa_cli.tasks.soil import Bucket, SoilGrid
from dipa_cli.tasks.soil_env import (
    SoilEnv,
    SoilSite,
    SoilTask,
    area_mask,
    area_outline,
)

GRID = SoilGrid(nx=48, ny=48, cell=0.05, x0=-1.2, y0=-1.2)
HOLE = (0.45, 1.15, -0.85, 0.85)
"""(x_min, x_max, y_min, y_max) of the hole the soil is dumped into (m)."""
HOLE_DEPTH = 0.3
PILE_CENTRE, PILE_HEIGHT, PILE_RADIUS = (-0.3, 0.0), 0.4, 0.6
TARGET_HEIGHT = 0.10
"""Success: no cell of the work area (every cell with its centre at x < HOLE[0]) has its soil
surface higher than this above the ground."""
BUCKET = Bucket(length=0.4, width=0.5, capacity=0.04, hold_angle=0.0, empty_angle=-0.05)
DUMP = (0.6, 0.0, 1.0, -0.1)

_in_hole = area_mask(GRID, HOLE)
_xs, _ = GRID.centres()
SITE = SoilSite(
    name="soil_flatten", grid=GRID, bucket=BUCKET, repose_angle=math.radians(35),
    base=np.where(_in_hole, -HOLE_DEPTH, 0.0),
    pile_centre=PILE_CENTRE, pile_height=PILE_HEIGHT, pile_radius=PILE_RADIUS, soil_area=~_in_hole,
    pile_region=_xs < HOLE[0],
    limits=((-1.0, 0.8), (-0.9, 0.9), (-0.1, 0.8), (-0.1, 0.4)),
    start=(0.2, 0.0, 0.6, 0.1),
    action_limit=(1.2, 1.2, 1.2, 0.5),
    markers=area_outline("hole", HOLE, 0.005, "0.2 0.2 0.2 1"),
)


class SoilFlattenTask(SoilTask):
    """Level a soil pile to 10 cm by digging its top into the hole in front; see the module
    docstring. Success: ``pile.height`` ≤ ``TARGET_HEIGHT`` (the highest cell of the work area)."""

    name = "soil_flatten"
    judge = "scripted"
    env_id = "dipa/SoilFlatten-v0"
    pa_modes = (Mode(0, "excavate", True), Mode(1, "dump", False))
    automatic = {1: DUMP}
    grid_shape = GRID.shape


class SoilFlattenEnv(SoilEnv):
    """## Description
    A bucket (footprint 0.4 m along X × 0.5 m, capacity 40 L) on X/Y/Z slide joints and a pitch
    hinge θ levels a conical pile of soil (0.4 m high, radius 0.6 m, centred at x = −0.3 m) on a
    2.4 m × 2.4 m heightfield of 48 × 48 cells of 5 cm. In front of it (+X) is a hole 0.3 m
    deep, x ∈ [0.45, 1.15] m, y ∈ [−0.85, 0.85] m. The soil is the model of
    ``dipa_cli.tasks.soil``: the bucket cuts, at its edge height Z, the soil under its footprint
    into its load (a fraction per step that falls with the density), holds the load while
    θ ≥ 0 and lets it fall between θ = 0 and −0.05 rad; the surface relaxes to 35°. The bucket
    passes through the soil (no contacts). One step is 0.1 s.

    ## Action Space
    ``Box(-limit, limit, (4,), float32)``, limit = (1.2, 1.2, 1.2, 0.5), clipped to it:

    | Num | Action           | Unit  | Joint target moves by  | Joint range      |
    |-----|------------------|-------|------------------------|------------------|
    | 0   | `velocity.x`     | m/s   | Ẋ · 0.1 s per step     | X ∈ [−1.0, 0.8]  |
    | 1   | `velocity.y`     | m/s   | Ẏ · 0.1 s              | Y ∈ [−0.9, 0.9]  |
    | 2   | `velocity.z`     | m/s   | Ż · 0.1 s              | Z ∈ [−0.1, 0.8]  |
    | 3   | `velocity.theta` | rad/s | θ̇ · 0.1 s              | θ ∈ [−0.1, 0.4]  |

    ## Observation Space
    ``Box(low, high, (14 + k², ), float32)``:

    | Num   | Observation | Unit | Meaning |
    |-------|-------------|------|---------|
    | 0–2   | `bucket.x/y/z` | m | the cutting edge's centre (Z: its height) |
    | 3     | `bucket.theta` | rad | bucket curl; holds its load from 0 up |
    | 4–7   | `bucket.vx/vy/vz/vtheta` | m/s, rad/s | joint velocities |
    | 8     | `bucket.load` | – | load / capacity, 0…1 |
    | 9–11  | `pile.x/y/height` | m | centre and surface height of the work area's highest cell |
    | 12    | `excavations` | – | passes of the edge through the soil that cut some |
    | 13    | `ahead.height` | m | highest surface one footprint length on the bucket's −X side |
    | 14…   | `height_map.r.c` | m | with ``height_map`` = k: k × k block means of the surface (row r along Y) |

    ## Starting State
    Bucket at (0.2, 0, 0.6) m, θ = 0.1, at rest; the pile as above; soil density
    0.65 + U(−0.05, 0.05) (``info["density"]``), drawn from ``self.np_random``.

    ## Episode End
    Terminated (reward 1) when `pile.height` ≤ 0.10 m: every cell of the work area (centre at
    x < 0.45 m) is at most 10 cm above the ground. Truncated by the registered limit, 400 steps.

    ## Arguments
    ``gymnasium.make("dipa/SoilFlatten-v0", height_map=0, render_mode=None)``;
    ``"rgb_array"`` renders the ``overview`` camera, ``"depth_array"`` the top-down ``top``
    camera's depth (m).
    """

    site = SITE

    def _success(self, obs: np.ndarray) -> bool:
        return bool(obs[11] <= TARGET_HEIGHT)
