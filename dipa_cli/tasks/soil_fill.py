"""Soil filling (paper: "User study with a real robot", there a UR5e with a bucket and beads).

A bucket takes soil from a pile on the right (x < 0) and fills a square dump area on the left
(+X is the paper's "left"). With partial automation the modes are 0 "excavate" (manual),
1 "move_left" (automatic, (Ẋ, Ẏ, Ż, θ̇) = (0.5 m/s, 0, 0, 0)), 2 "drop" (manual: put the
load precisely where the dump area is still empty) and 3 "move_right" (automatic,
(−0.5 m/s, 0, 0, 0)); cycle 0→1→2→3→0. The automatic modes keep θ, so the soil is carried
in the bucket and released only by the operator tilting it in mode 2.

The dump area's state is what the paper's depth features give: the occupancy (share of
cells covered by at least 5 mm of soil) of each of its 5 × 5 blocks.

The pile's centre moves by up to 2 cm in X and Y from episode to episode (``PILE_SHIFT``): the
paper's real pile of beads, heaped again by hand, never lay the same way twice, and ±2 cm is the
paper's start noise of pick-and-place's objects.

Units and the soil model: ``soil_env`` and ``soil``. The task class is pure description; the
env builds the MuJoCo scene when constructed.
"""

from __future__ import annotations

import math

import numpy as np

from dipa_cli.tasks.base import Mode, TaskConfigError
from dipa_cli.tasks.soil import Bucket, SoilGrid, block_means
from dipa_cli.tasks.soil_env import (
    COMMON_STATE,
    SoilEnv,
    SoilSite,
    SoilTask,
    area_outline,
)

GRID = SoilGrid(nx=48, ny=32, cell=0.02, x0=-0.48, y0=-0.32)
PILE_CENTRE, PILE_HEIGHT, PILE_RADIUS = (-0.25, 0.0), 0.08, 0.18
PILE_SHIFT = 0.02
"""Each episode moves the pile's centre by U(−2 cm, 2 cm) in X and in Y."""
DUMP_AREA = (0.16, 0.36, -0.10, 0.10)
"""(x_min, x_max, y_min, y_max) of the dump area (m): 10 × 10 cells."""
BLOCKS = 5
"""The dump area's occupancy is observed in BLOCKS × BLOCKS blocks (2 × 2 cells each)."""
OCCUPIED_DEPTH = 0.005
"""A cell of the dump area is occupied when at least this much soil (m) covers it."""
SUCCESS_OCCUPANCY = 0.85
"""Success: more than this share of the dump area's cells is occupied (paper: 85 %)."""
BUCKET = Bucket(length=0.06, width=0.10, capacity=4e-4, hold_angle=0.4, empty_angle=-0.1)
MOVE_LEFT = (0.5, 0.0, 0.0, 0.0)
MOVE_RIGHT = (-0.5, 0.0, 0.0, 0.0)

DUMP_ROWS = GRID.cells_between(DUMP_AREA[2], DUMP_AREA[3], "y")
DUMP_COLUMNS = GRID.cells_between(DUMP_AREA[0], DUMP_AREA[1], "x")
DUMP_CELLS = (DUMP_ROWS.stop - DUMP_ROWS.start) * (DUMP_COLUMNS.stop - DUMP_COLUMNS.start)
_xs, _ = GRID.centres()
SITE = SoilSite(
    name="soil_fill", grid=GRID, bucket=BUCKET, repose_angle=math.radians(25),
    base=np.zeros(GRID.shape), pile_centre=PILE_CENTRE, pile_height=PILE_HEIGHT, pile_radius=PILE_RADIUS,
    soil_area=np.ones(GRID.shape, bool), pile_shift=PILE_SHIFT,
    pile_region=_xs < 0.0,
    limits=((-0.42, 0.42), (-0.25, 0.25), (-0.02, 0.25), (-0.4, 1.0)),
    start=(-0.05, 0.0, 0.15, 0.5),
    action_limit=(0.6, 0.6, 0.6, 1.0),
    markers=area_outline("dump_area", DUMP_AREA, 0.002, "0.2 0.35 0.85 1"),
)
OCCUPANCY_STATE = tuple(f"dump.occupancy.{r}.{c}" for r in range(BLOCKS) for c in range(BLOCKS))


def block_centres() -> np.ndarray:
    """(BLOCKS, BLOCKS, 2): X, Y of each occupancy block's centre (row r along Y)."""
    x0, x1, y0, y1 = DUMP_AREA
    xs = x0 + (np.arange(BLOCKS) + 0.5) * (x1 - x0) / BLOCKS
    ys = y0 + (np.arange(BLOCKS) + 0.5) * (y1 - y0) / BLOCKS
    return np.stack(np.meshgrid(xs, ys), axis=-1)


class SoilFillTask(SoilTask):
    """Fill the dump area from the pile; see the module docstring. Success: the mean of the
    ``dump.occupancy.r.c`` blocks (= the share of occupied cells) exceeds 0.85."""

    name = "soil_fill"
    judge = "scripted"
    env_id = "dipa/SoilFill-v0"
    pa_modes = (Mode(0, "excavate", True), Mode(1, "move_left", False), Mode(2, "drop", True),
                Mode(3, "move_right", False))
    automatic = {1: MOVE_LEFT, 3: MOVE_RIGHT}
    task_state = OCCUPANCY_STATE
    grid_shape = GRID.shape

    def __init__(self, partial_automation: bool = True, max_steps: int | None = None, height_map: int = 0,
                 lift_past_carry: bool = False):
        """``lift_past_carry``: the scripted operator's lift aims past the pose that ends the
        excavation (``operators.scripted_soil.SoilFillController.LIFT_PAST``) instead of at it;
        the switch itself, the scene and success are the same (docs/results-soil.md, "Why every
        method is at 0 % at 3 demonstrations")."""
        super().__init__(partial_automation, max_steps, height_map)
        if not isinstance(lift_past_carry, bool):
            raise TaskConfigError(f"lift_past_carry must be true or false, got {lift_past_carry!r}")
        self.lift_past_carry = lift_past_carry

    @property
    def config(self) -> dict:
        # the option only when set: datasets and checkpoints of the default stay byte-identical
        return {**super().config, **({"lift_past_carry": True} if self.lift_past_carry else {})}

    def occupancy(self, state: np.ndarray) -> np.ndarray:
        """(..., BLOCKS, BLOCKS) occupancy of the dump area's blocks."""
        first = self.index(OCCUPANCY_STATE[0])
        return state[..., first:first + BLOCKS**2].reshape(*state.shape[:-1], BLOCKS, BLOCKS)


class SoilFillEnv(SoilEnv):
    """## Description
    A bucket (footprint 6 cm along X × 10 cm, capacity 0.4 L) on X/Y/Z slide joints and a
    pitch hinge θ moves soil from a conical pile (8 cm high, radius 18 cm, centred at
    x = −0.25 m) to a 20 cm × 20 cm dump area, x ∈ [0.16, 0.36] m, |y| ≤ 0.10 m, on a
    0.96 m × 0.64 m heightfield of 48 × 32 cells of 2 cm. The soil is the model of
    ``dipa_cli.tasks.soil``: the bucket cuts, at its edge height Z, the soil under its footprint
    into its load (a fraction per step that falls with the density), holds the load while
    θ ≥ 0.4 rad and lets it fall, proportionally, as θ goes down to −0.1; the surface relaxes to
    25°. The bucket passes through the soil (no contacts). One step is 0.1 s.

    ## Action Space
    ``Box(-limit, limit, (4,), float32)``, limit = (0.6, 0.6, 0.6, 1.0), clipped to it:

    | Num | Action           | Unit  | Joint target moves by  | Joint range       |
    |-----|------------------|-------|------------------------|-------------------|
    | 0   | `velocity.x`     | m/s   | Ẋ · 0.1 s per step     | X ∈ [−0.42, 0.42] |
    | 1   | `velocity.y`     | m/s   | Ẏ · 0.1 s              | Y ∈ [−0.25, 0.25] |
    | 2   | `velocity.z`     | m/s   | Ż · 0.1 s              | Z ∈ [−0.02, 0.25] |
    | 3   | `velocity.theta` | rad/s | θ̇ · 0.1 s              | θ ∈ [−0.4, 1.0]   |

    ## Observation Space
    ``Box(low, high, (39 + k², ), float32)``:

    | Num   | Observation | Unit | Meaning |
    |-------|-------------|------|---------|
    | 0–2   | `bucket.x/y/z` | m | the cutting edge's centre (Z: its height) |
    | 3     | `bucket.theta` | rad | bucket curl; holds its full load from 0.4 up |
    | 4–7   | `bucket.vx/vy/vz/vtheta` | m/s, rad/s | joint velocities |
    | 8     | `bucket.load` | – | load / capacity, 0…1 |
    | 9–11  | `pile.x/y/height` | m | centre and surface height of the highest cell at x < 0 |
    | 12    | `excavations` | – | passes of the edge through the soil that cut some |
    | 13    | `ahead.height` | m | highest surface one footprint length on the bucket's −X side |
    | 14–38 | `dump.occupancy.r.c` | – | occupied share of block (r along Y, c along X), 0…1 |
    | 39…   | `height_map.r.c` | m | with ``height_map`` = k: k × k block means of the surface |

    ## Starting State
    Bucket at (−0.05, 0, 0.15) m, θ = 0.5, at rest; the pile as above, its centre moved by
    U(−2 cm, 2 cm) in X and in Y (``info["pile_centre"]``); the dump area empty; soil density
    0.65 + U(−0.05, 0.05) (``info["density"]``); both drawn from ``self.np_random``.

    ## Episode End
    Terminated (reward 1) when more than 85 % of the dump area's 100 cells (86 or more) are
    covered by at least 5 mm of soil: the mean of the occupancy blocks exceeds 0.85.
    Truncated by the registered limit, 400 steps.

    ## Arguments
    ``gymnasium.make("dipa/SoilFill-v0", height_map=0, render_mode=None)``; ``"rgb_array"``
    renders the ``overview`` camera, ``"depth_array"`` the top-down ``top`` camera's depth (m).
    """

    site = SITE
    task_state_bounds = ((0.0, 1.0),) * BLOCKS**2

    def _task_observation(self) -> np.ndarray:
        soil = self.soil
        depth = soil.height[DUMP_ROWS, DUMP_COLUMNS] - soil.base[DUMP_ROWS, DUMP_COLUMNS]
        return block_means((depth >= OCCUPIED_DEPTH).astype(np.float64), BLOCKS).ravel()

    def _success(self, obs: np.ndarray) -> bool:
        first = len(COMMON_STATE)
        occupied = round(float(obs[first:first + BLOCKS**2].sum()) * DUMP_CELLS / BLOCKS**2)
        return occupied / DUMP_CELLS > SUCCESS_OCCUPANCY
