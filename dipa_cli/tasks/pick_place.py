"""Multi-object pick-and-place (paper: "Multi-object pick-and-place simulation").

Units. Every position in the state and the action is in centimetres of the task frame, which is
the MuJoCo world frame (whose unit is the metre): one unit is 1 cm = 0.01 m of the scene, at
real scale, so the paper's figures (5 cm per step, thresholds at +15/0/−15 cm, U(−2 cm, 2 cm)
noise) are used as they are. θ is the gripper opening in radians of a rack-and-pinion drive
that moves each finger 3 cm per radian: θ = 0 closed, θ = 1 fully open (8 cm between the pads);
a held 4 cm box keeps θ ≈ 0.33. One control step is 0.1 s (10 Hz).

The task class is pure description (no mujoco import); ``PickPlaceEnv`` builds the MuJoCo
scene when it is constructed.
"""

from __future__ import annotations

from array import array
from typing import Any

import gymnasium
import numpy as np

from dipa_cli.tasks.base import ConstantAutomation, Mode, Task, TaskConfigError, TaskFlag
from dipa_cli.tasks.rendering import OverviewRendering

# Scene geometry, in task units (cm) ---------------------------------------------------------
UNIT_M = 0.01
"""Metres of the MuJoCo scene per position unit of the state and the action."""
BOX_HALF = 2.0
ROW_SPACING = 12.0
"""Object i starts and ends in row y_i; rows this far apart keep an open finger clear of the
neighbouring row's box while the gripper travels along its own row."""
PICK_X = -25.0
PLACE_X = 30.0
INITIAL_NOISE = 2.0
WHITE_AREA = (-35.0, -15.0, -20.0, 20.0)
BLUE_AREA = (20.0, 40.0, -20.0, 20.0)
"""(x_min, x_max, y_min, y_max) of the start and goal areas."""
REST_TOLERANCE = 0.3
"""A box rests on the floor when its centre is at most this far above BOX_HALF."""
THRESHOLDS = {"xl": 15.0, "xm": 0.0, "xs": -15.0}
GRIPPER_START = (30.0, 0.0, 8.0)
GRIPPER_LIMITS = ((-45.0, 45.0), (-25.0, 25.0), (0.5, 30.0))
"""Reach of the gripper reference point, the centre between the fingertips; z ≥ 0.5 keeps the
fingertips off the floor, whose friction would stop them closing."""
FINGER_TRAVEL = 3.0
"""cm each finger moves per radian of θ."""
FINGER_CLOSED_HALF_GAP = 1.0
FINGER_LENGTH = 6.0
ACTION_LIMIT = np.array([10.0, 10.0, 10.0, 2.0], np.float32)
"""Twice the automatic actions, so that a disturbed action on the automatic segments (DART, BC)
is executed as recorded instead of clipped on one side; a θ target beyond [0, 1] saturates."""

_LOWEST_ACTION = -ACTION_LIMIT
_ACTION_BOUNDS = tuple(zip(_LOWEST_ACTION.tolist(), ACTION_LIMIT.tolist()))
_UNIT_M_SINGLE = float(np.float32(UNIT_M))

MOVE_LEFT_OPEN = np.array([-5.0, 0.0, 0.0, 1.0], np.float32)
MOVE_UP_RIGHT_CLOSE = np.array([5.0, 0.0, 3.0, -1.0], np.float32)

# Control step: 25 physics steps of 4 ms. The finger targets change first and get 20 ms alone,
# so a grasp closes before the arm lifts and a release opens before the arm moves away; then the
# arm targets move linearly to their new values over 40 ms (a 5 cm jump of a stiff servo's target
# whips the arm and whatever it holds); 40 ms let the arm settle, so each state is nearly at rest.
TIMESTEP = 0.004
FINGER_SUBSTEPS = 5
RAMP_CHUNKS = 5
RAMP_CHUNK_SUBSTEPS = 2
SETTLE_SUBSTEPS = 10
ARM_OMEGA = 150.0
"""Natural frequency (rad/s) of the critically damped X/Y/Z servos."""
FINGER_STIFFNESS = 1000.0
"""N/m at each finger. A held box stops each finger 1 cm short of its closed target, so the
fingers squeeze it with about their force limit (10 N)."""
SUBSTEPS = FINGER_SUBSTEPS + RAMP_CHUNKS * RAMP_CHUNK_SUBSTEPS + SETTLE_SUBSTEPS
SOLREF = 2 * TIMESTEP
"""Time constant (s) of contacts and of the finger mirror: as stiff as MuJoCo allows at this
timestep (it raises a shorter one to twice the timestep)."""

MAX_OBJECTS = 3

PACES = ("paper", "fast")
"""How fast the scripted operator moves by hand (``operators/scripted.py``): ``paper`` at a
careful person's speed, for episodes of the paper's length; ``fast`` up to 3 cm per step, for
quick tests and the demo. The learned policies imitate that motion, so it is part of the task's
config and every dataset records it."""


OPERATOR_STYLES = ("manual", "pa_segments")
"""How the scripted operator drives without partial automation (``operators/scripted.py``):
``manual`` does everything by hand, each step's action decided from the state and bounded by
the pace; ``pa_segments`` walks the partially automated variant's segments with a counter of
its own and gives, in the automatic ones, their automatic action (a 5 cm step and a closing
grasp as one jump of the label). With partial automation the operator switches modes and the
option does not apply."""


OPERATOR_HEIGHTS = ("fixed", "varied")
"""Driving by hand (no partial automation, ``operator_style`` manual): the heights at which the
scripted operator hovers on its way to a box and carries it. ``fixed``: the same in every
episode (``HOVER_Z``, ``CARRY_Z`` of ``operators/scripted.py``), so that in undisturbed
demonstrations a gripper below the hover height is only ever seen above a box, going down for
it. ``varied``: drawn per episode, each uniform in ``VARIED_HEIGHTS``, as a person's vary from
one demonstration to the next. Recorded in the task config only when ``varied``."""
VARIED_HEIGHTS = (6.0, 9.0)
"""cm of the gripper above the floor: from just over ``CLEAR_Z`` (5 cm) to 1 cm above where it starts."""


def manual_step_limit(n_objects: int) -> int:
    """The default ``max_steps`` of the ``manual`` style at the paper's pace: every motion by
    hand at 0.5 cm per step takes about 250 steps per box (docs/tasks.md)."""
    return 400 * n_objects


def fast_step_limit(n_objects: int) -> int:
    """The default ``max_steps`` at the fast pace; at the paper's, the registered env's limit."""
    return 100 * n_objects + 50


def row_y(n_objects: int) -> np.ndarray:
    """Y of each object's row (start and target), centred on y = 0."""
    return (np.arange(n_objects) - (n_objects - 1) / 2) * ROW_SPACING


_RESTING_LOW = np.array([BLUE_AREA[0], BLUE_AREA[2], -np.inf], np.float32)
_RESTING_HIGH = np.array([BLUE_AREA[1], BLUE_AREA[3], BOX_HALF + REST_TOLERANCE], np.float32)


def resting_in_blue_area(objects: np.ndarray) -> np.ndarray:
    """Which boxes rest on the floor with their centre inside the blue area.

    ``objects`` has shape (..., N, 3) in task units; held against the floor counts as resting.
    """
    return ((objects >= _RESTING_LOW) & (objects <= _RESTING_HIGH)).all(axis=-1)


_X_LOW, _Y_LOW, _ = _RESTING_LOW.tolist()
_X_HIGH, _Y_HIGH, _Z_HIGH = _RESTING_HIGH.tolist()


def rests_in_blue_area(x, y, z) -> bool:
    """``resting_in_blue_area`` of one box whose centre is given as three scalars, for the
    per-step code of the env and the scripted operator: the bounds are the float32 ones, so a
    float32, a float64 or a Python float is compared as the array function compares it."""
    return _X_LOW <= x <= _X_HIGH and _Y_LOW <= y <= _Y_HIGH and z <= _Z_HIGH


class PickPlaceTask(ConstantAutomation, Task):
    """Move N boxes from the white area to the blue area; see the module docstring for units.

    With partial automation the modes are 0 "move_left_open" (automatic, ΔX,ΔY,ΔZ,Δθ =
    −5, 0, 0, +1), 1 "reach" (manual), 2 "move_up_right_close" (automatic, +5, 0, +3, −1) and
    3 "place" (manual), cycle 0→1→2→3→0; the operator ends mode 2 once the gripper X passes the
    threshold (``xl`` +15 cm, ``xm`` 0, ``xs`` −15 cm) and the action policy does not see θ.
    Without it there is one manual mode and the operator does every segment by hand.
    An episode succeeds when every box rests in the blue area (``resting_in_blue_area``).
    ``pace`` is the scripted operator's speed by hand (``PACES``); ``operator_style`` how it
    drives without partial automation (``OPERATOR_STYLES``; with it, the option is accepted
    and left out of ``config``, which is as it was before the option); ``operator_heights``
    whether, driving by hand, its hover and carry heights vary per episode
    (``OPERATOR_HEIGHTS``; in ``config`` only without PA and when they do). ``max_steps`` defaults
    to ``fast_step_limit`` at the fast pace, at the paper's to ``manual_step_limit`` for the
    manual style without partial automation and to the registered limit otherwise.
    """

    name = "pick_place"
    options_added_later = {"pace": "fast"}
    """Before ``pace`` existed the scripted operator moved up to 3 cm per step by hand."""
    judge = "scripted"
    cameras = ("overview",)
    flags = (TaskFlag("--objects", "n_objects", "Pick-and-place: number of objects N.",
                      "Pick-and-place: number of objects N; repeat for several (--objects 1 --objects 2).",
                      int_range=(1, MAX_OBJECTS), dataset_suffix="-n{}"),
             TaskFlag("--threshold", "threshold", "Pick-and-place: where the automatic lift ends (X_L +15, X_M 0, "
                      "X_S -15 cm).", "Pick-and-place: where the automatic lift ends (X_L +15, X_M 0, X_S -15 cm); "
                      "repeat for several.", choices=tuple(THRESHOLDS)))
    variant_options = ("n_objects", "threshold", "pace", "operator_style", "operator_heights")

    @classmethod
    def implied_options(cls, config: dict[str, Any]) -> dict[str, Any]:
        """No-PA datasets recorded before ``operator_style`` existed were driven ``pa_segments``."""
        implied = super().implied_options(config)
        if config.get("partial_automation") is False and "operator_style" not in config:
            implied["operator_style"] = "pa_segments"
        return implied

    @classmethod
    def variant_title(cls, variant: dict[str, Any]) -> str:
        n, threshold, pace, style, heights = (variant.get(key) for key in cls.variant_options)
        parts = []
        if n is not None:
            parts.append(f"N = {n}")
        if threshold is not None:
            parts.append(f"threshold {threshold.upper()}")
        if pace is not None and pace != "paper":
            parts.append(f"{pace} pace")
        if style == "pa_segments":
            parts.append("operator walking PA's segments")
        if heights == "varied":
            parts.append("varied heights")
        return ", ".join(parts) or "all runs"

    @classmethod
    def drawing(cls, config: dict[str, Any]) -> dict[str, Any]:
        task = cls()
        return {"areas": {"white area": (WHITE_AREA, "white"), "blue area": (BLUE_AREA, "#3459d9")},
                "threshold_x": THRESHOLDS.get(config.get("threshold", "xl")),
                "unit": dict(zip(task.action_names, task.action_units))["delta.x"]}

    def __init__(self, n_objects: int = 1, threshold: str = "xl", partial_automation: bool = True,
                 pace: str = "paper", operator_style: str = "manual", operator_heights: str = "fixed",
                 max_steps: int | None = None):
        if type(n_objects) is not int or not 1 <= n_objects <= MAX_OBJECTS:
            raise TaskConfigError(f"n_objects must be 1, 2 or 3, got {n_objects!r}")
        if threshold not in THRESHOLDS:
            raise TaskConfigError(f"threshold must be one of {', '.join(THRESHOLDS)}, got {threshold!r}")
        if not isinstance(partial_automation, bool):
            raise TaskConfigError(f"partial_automation must be true or false, got {partial_automation!r}")
        if pace not in PACES:
            raise TaskConfigError(f"pace must be one of {', '.join(PACES)}, got {pace!r}")
        if operator_style not in OPERATOR_STYLES:
            raise TaskConfigError(f"operator_style must be one of {', '.join(OPERATOR_STYLES)}, "
                                  f"got {operator_style!r}")
        if operator_heights not in OPERATOR_HEIGHTS:
            raise TaskConfigError(f"operator_heights must be one of {', '.join(OPERATOR_HEIGHTS)}, "
                                  f"got {operator_heights!r}")
        if operator_heights != "fixed" and partial_automation is False and operator_style != "manual":
            raise TaskConfigError("operator_heights applies to the operator driving by hand "
                                  "(operator_style=manual) only")
        self.env_id = f"dipa/PickPlace{n_objects}-v0"
        self.operator_style = operator_style
        """Without partial automation, how the scripted operator drives (``OPERATOR_STYLES``)."""
        self.operator_heights = operator_heights
        """Driving by hand, whether the operator's hover and carry heights vary (``OPERATOR_HEIGHTS``)."""
        by_hand = not partial_automation and operator_style == "manual"
        if max_steps is None:
            max_steps = (fast_step_limit(n_objects) if pace == "fast"
                         else manual_step_limit(n_objects) if by_hand
                         else gymnasium.spec(self.env_id).max_episode_steps)
        elif type(max_steps) is not int or max_steps < 1:
            raise TaskConfigError(f"max_steps must be a positive integer, got {max_steps!r}")
        self.n_objects = n_objects
        self.threshold = threshold
        self._partial_automation = partial_automation
        self.pace = pace
        self._max_steps = max_steps
        self.threshold_x = THRESHOLDS[threshold]
        self.targets = np.stack([np.full(n_objects, PLACE_X), row_y(n_objects)], axis=1)
        """(N, 2) X, Y where the scripted operator puts each box."""

        if partial_automation:
            self._modes = (Mode(0, "move_left_open", False), Mode(1, "reach", True),
                           Mode(2, "move_up_right_close", False), Mode(3, "place", True))
            self._cycle = (0, 1, 2, 3)
        else:
            self._modes = (Mode(0, "manual", True),)
            self._cycle = (0,)
        self._auto_table = np.zeros((len(self._modes), len(ACTION_LIMIT)), np.float32)
        if partial_automation:
            self._auto_table[0], self._auto_table[2] = MOVE_LEFT_OPEN, MOVE_UP_RIGHT_CLOSE
        objects = [f"object{i}.{axis}" for i in range(n_objects) for axis in "xyz"]
        self._state_names = ("gripper.x", "gripper.y", "gripper.z", "gripper.theta", *objects, "n_moved")

    @property
    def config(self) -> dict[str, Any]:
        style = {} if self._partial_automation else {"operator_style": self.operator_style}
        if not self._partial_automation and self.operator_heights != "fixed":
            style["operator_heights"] = self.operator_heights
        return {"n_objects": self.n_objects, "threshold": self.threshold,
                "partial_automation": self._partial_automation, "pace": self.pace, **style,
                "max_steps": self._max_steps}

    @property
    def modes(self) -> tuple[Mode, ...]:
        return self._modes

    @property
    def cycle(self) -> tuple[int, ...]:
        return self._cycle

    @property
    def state_names(self) -> tuple[str, ...]:
        return self._state_names

    @property
    def environment_state_names(self) -> tuple[str, ...]:
        return self._state_names[4:]

    @property
    def action_names(self) -> tuple[str, ...]:
        return ("delta.x", "delta.y", "delta.z", "delta.theta")

    @property
    def action_units(self) -> tuple[str, ...]:
        return ("cm", "cm", "cm", "rad")

    @property
    def action_policy_inputs(self) -> tuple[str, ...]:
        if self._partial_automation:
            return tuple(n for n in self._state_names if n != "gripper.theta")
        return self._state_names

    @property
    def fps(self) -> int:
        return round(1 / (TIMESTEP * SUBSTEPS))

    @property
    def max_steps(self) -> int:
        return self._max_steps

    def make_env(self, render_mode: str | None = None):
        return gymnasium.make(self.env_id, threshold=self.threshold,
                              render_mode=render_mode, max_episode_steps=self._max_steps)

    # State layout, for operators and analysis ------------------------------------------------

    def gripper(self, state: np.ndarray) -> np.ndarray:
        """(..., 4): X, Y, Z, θ."""
        return state[..., :4]

    def objects(self, state: np.ndarray) -> np.ndarray:
        """(..., N, 3): each box's centre."""
        return state[..., 4:4 + 3 * self.n_objects].reshape(*state.shape[:-1], self.n_objects, 3)


def _scene_xml(n_objects: int, threshold_x: float) -> str:
    """MJCF of the scene in metres; the threshold line is drawn only (it has no physics).

    Sleeping is on: a box left at rest is not simulated until something touches it, which
    makes a control step with three boxes about 1.3× cheaper (``benchmarks/bench_env.py``).
    The integrator is MuJoCo's default, Euler, under which a servo's damping is explicit: a
    critically damped servo is stable while b = dt·kv/m = 2·ω·dt < 2, and its velocity starts
    to alternate in sign from one step to the next as b grows past 1. At 4 ms the arm
    (ω = 150 rad/s) has b = 1.2 and a finger (ω = 141 rad/s) b = 1.13; at their former 4000 N/m
    (b = 2.26 at 4 ms) a finger rang through its whole opening, which is why the scene ran at
    2.5 ms until the fingers were made softer (docs/tasks.md). The gripper's geoms collide with
    the boxes only (the joint limits keep them off the floor and the walls): fewer collision
    tests, the same trajectories."""
    u = UNIT_M
    r = FINGER_TRAVEL * u
    hand_mass, finger_mass = 0.1, 0.05
    arm_mass = hand_mass + 2 * finger_mass
    arm_kp, arm_kv = arm_mass * ARM_OMEGA**2, 2 * arm_mass * ARM_OMEGA
    finger_kv = 2 * np.sqrt(FINGER_STIFFNESS * finger_mass)
    # The θ actuator drives the left finger through gear 1/r, so its gains scale by r² and its
    # force by r; the right finger mirrors the left through a joint equality, which centres a
    # held box (two separately force-limited fingers would let it float sideways).
    finger_kp_theta, finger_kv_theta, finger_force_theta = FINGER_STIFFNESS * r**2, finger_kv * r**2, 10.0 * r

    def area(name, bounds, rgba):
        x0, x1, y0, y1 = (b * u for b in bounds)
        return (f'<geom name="{name}" type="box" size="{(x1 - x0) / 2} {(y1 - y0) / 2} 0.0005" '
                f'pos="{(x0 + x1) / 2} {(y0 + y1) / 2} 0.0005" rgba="{rgba}" class="visual"/>')

    colours = ("0.85 0.3 0.1 1", "0.1 0.6 0.3 1", "0.8 0.7 0.1 1")
    boxes = "\n".join(
        f'<body name="object{i}" pos="{PICK_X * u} {y * u} {BOX_HALF * u}"><freejoint name="object{i}"/>'
        f'<geom name="object{i}" type="box" size="{BOX_HALF * u} {BOX_HALF * u} {BOX_HALF * u}" '
        f'mass="0.05" friction="0.5 0.005 0.0001" rgba="{colours[i]}" class="box"/></body>'
        for i, y in enumerate(row_y(n_objects)))
    wall_x, wall_y = 0.5, 0.32
    walls = "\n".join(
        f'<geom type="box" size="{sx} {sy} 0.025" pos="{px} {py} 0.025" rgba="0.5 0.5 0.5 1" class="scenery"/>'
        for sx, sy, px, py in ((0.005, wall_y, -wall_x - 0.005, 0), (0.005, wall_y, wall_x + 0.005, 0),
                               (wall_x, 0.005, 0, -wall_y - 0.005), (wall_x, 0.005, 0, wall_y + 0.005)))
    half_gap, length = FINGER_CLOSED_HALF_GAP * u, FINGER_LENGTH * u
    fingers = "\n".join(
        f'<body name="finger_{side}" gravcomp="1">'
        f'<joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {r}"/>'
        f'<geom name="finger_{side}" type="box" size="0.02 0.005 {length / 2}" '
        f'pos="0 {sign * (half_gap + 0.005)} {length / 2}" condim="4" friction="1.5 0.005 0.0001" '
        f'mass="{finger_mass}" rgba="0.2 0.2 0.25 1"/></body>'
        for side, sign in (("left", -1), ("right", 1)))
    (x0, x1), (y0, y1), (z0, z1) = ((lo * u, hi * u) for lo, hi in GRIPPER_LIMITS)
    arm = f'kp="{arm_kp}" kv="{arm_kv}" forcerange="-30 30"'
    finger = (f'gear="{1 / r}" kp="{finger_kp_theta}" kv="{finger_kv_theta}" '
              f'forcerange="{-finger_force_theta} {finger_force_theta}" ctrlrange="0 1"')
    return f"""
<mujoco model="dipa_pick_place_{n_objects}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="10" integrator="Euler">
    <flag sleep="enable"/>
  </option>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/></visual>
  <default>
    <geom solref="{SOLREF} 1"/>
    <default class="visual"><geom contype="0" conaffinity="0"/></default>
    <!-- collision bits: the gripper 1, the floor and the walls 2, the boxes both -->
    <default class="scenery"><geom contype="2" conaffinity="2"/></default>
    <default class="box"><geom contype="3" conaffinity="3"/></default>
  </default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="0 -0.85 0.75" xyaxes="1 0 0 0 0.66 0.75"/>
    <geom name="floor" type="plane" size="0.6 0.4 0.01" friction="0.5 0.005 0.0001" rgba="0.55 0.55 0.5 1"
          class="scenery"/>
    {area("white_area", WHITE_AREA, "1 1 1 1")}
    {area("blue_area", BLUE_AREA, "0.2 0.35 0.85 1")}
    <geom name="threshold" type="box" size="0.001 {wall_y} 0.0006" pos="{threshold_x * u} 0 0.0006"
          rgba="0.1 0.1 0.1 1" class="visual"/>
    {walls}
    <body name="hand" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="{x0} {x1}"/>
      <joint name="y" type="slide" axis="0 1 0" range="{y0} {y1}"/>
      <joint name="z" type="slide" axis="0 0 1" range="{z0} {z1}"/>
      <geom name="palm" type="box" size="0.02 0.06 0.01" pos="0 0 {length + 0.01}" mass="{hand_mass}"
            rgba="0.6 0.6 0.65 1"/>
      {fingers}
    </body>
    {boxes}
  </worldbody>
  <actuator>
    <position name="x" joint="x" {arm} ctrlrange="{x0} {x1}"/>
    <position name="y" joint="y" {arm} ctrlrange="{y0} {y1}"/>
    <position name="z" joint="z" {arm} ctrlrange="{z0} {z1}"/>
    <position name="theta" joint="finger_left" {finger}/>
  </actuator>
  <equality><joint joint1="finger_right" joint2="finger_left" solref="{SOLREF} 1"/></equality>
</mujoco>"""


class PickPlaceEnv(OverviewRendering, gymnasium.Env):
    """## Description
    A parallel gripper on X/Y/Z slide joints moves N boxes (4 cm cubes, 50 g) from a white
    area on the left (x ∈ [−35, −15] cm) to a blue area on the right (x ∈ [20, 40] cm). Box i
    starts at (−25, yᵢ) cm and is meant for (30, yᵢ), with rows yᵢ 12 cm apart centred on
    y = 0. Every joint is position-controlled. One step is 0.1 s: the finger target changes
    first (20 ms), then the arm targets move linearly to their new values (40 ms) and the arm
    settles (40 ms). Units: 1 position unit = 1 cm; θ in rad, each finger moving 3 cm per rad.

    ## Action Space
    ``Box(-limit, limit, (4,), float32)``, limit = (10, 10, 10, 2); actions are clipped to it.

    | Num | Action        | Unit | New target                                 |
    |-----|---------------|------|--------------------------------------------|
    | 0   | `delta.x`     | cm   | gripper X now + ΔX, clipped to [−45, 45]   |
    | 1   | `delta.y`     | cm   | gripper Y now + ΔY, clipped to [−25, 25]   |
    | 2   | `delta.z`     | cm   | gripper Z now + ΔZ, clipped to [0.5, 30]   |
    | 3   | `delta.theta` | rad  | previous θ target + Δθ, clipped to [0, 1]  |

    The arm's targets start from where the gripper is (no wind-up); θ's target accumulates, so
    Δθ = −1 once keeps squeezing a held box with the fingers' force limit (10 N).

    ## Observation Space
    ``Box(low, high, (4 + 3N + 1,), float32)``, the task's state vector:

    | Num       | Observation                     | Unit | Range        |
    |-----------|---------------------------------|------|--------------|
    | 0–2       | `gripper.x/y/z`: fingertip centre | cm   | joint limits |
    | 3         | `gripper.theta`: opening        | rad  | [0, 1]       |
    | 4+3i…6+3i | `object{i}.x/y/z`: box centre   | cm   | inside walls |
    | 4+3N      | `n_moved`: boxes resting in the blue area | – | 0…N |

    ## Starting State
    Gripper at (30, 0, 8) cm, closed. Box i at (−25, yᵢ, 2) cm plus U(−2, 2) cm on X and Y,
    drawn from ``self.np_random``.

    ## Episode End
    Terminated (reward 1) when every box rests in the blue area: its centre inside the area's
    rectangle and at most 3 mm above its resting height (a box held against the floor counts).
    Truncated by the registered time limit, 200·N steps.

    ## Arguments
    ``gymnasium.make("dipa/PickPlace{N}-v0", threshold="xl", render_mode=None)``, N = 1, 2, 3.
    ``threshold`` only draws the mode-2 threshold line in renders; the mode logic lives in the
    task and the operator. ``render_mode="rgb_array"`` renders the ``overview`` camera.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, n_objects: int = 1, threshold: str = "xl", render_mode: str | None = None,
                 width: int = 320, height: int = 240):
        import mujoco

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if threshold not in THRESHOLDS:
            raise ValueError(f"threshold must be one of {', '.join(THRESHOLDS)}, got {threshold!r}")
        self._mujoco = mujoco
        self.n_objects = n_objects
        self.render_mode = render_mode
        self._render_size = (height, width)
        self._renderer = None
        self.model = mujoco.MjModel.from_xml_string(_scene_xml(n_objects, THRESHOLDS[threshold]))
        self.data = mujoco.MjData(self.model)

        # Views into MjData: the hand's joints come first in the tree, then the fingers', then
        # one free joint (7 numbers) per box, in order.
        self._qpos = qpos = self.data.qpos
        ctrl = self.data.ctrl
        arm, fingers = self.model.joint("x").qposadr[0], self.model.joint("finger_left").qposadr[0]
        boxes = self.model.joint("object0").qposadr[0]
        self._arm_qpos, self._finger_qpos = qpos[arm:arm + 3], qpos[fingers:fingers + 2]
        self._box_qpos = qpos[boxes:boxes + 7 * n_objects].reshape(n_objects, 7)
        self._arm_ctrl, self._theta_ctrl = ctrl[0:3], ctrl[3:4]
        self._arm_limits = self.model.actuator_ctrlrange[:3].tolist()
        self._ramp = [chunk / RAMP_CHUNKS for chunk in range(1, RAMP_CHUNKS + 1)]
        # The observation's positions in qpos, then the right finger in the slot of n_moved:
        # θ (slot 3) is computed from both fingers, n_moved written last.
        self._observed_qpos = np.array([arm, arm + 1, arm + 2, fingers]
                                       + [boxes + 7 * i + k for i in range(n_objects) for k in range(3)]
                                       + [fingers + 1])
        self._initial_boxes = np.stack([np.full(n_objects, PICK_X), row_y(n_objects)], axis=1)

        self.action_space = gymnasium.spaces.Box(-ACTION_LIMIT, ACTION_LIMIT, dtype=np.float32)
        (gx, gy, gz) = GRIPPER_LIMITS
        low = [gx[0] - 1, gy[0] - 1, 0.0, -0.05] + [-50.0, -32.0, 0.0] * n_objects + [0.0]
        high = [gx[1] + 1, gy[1] + 1, gz[1] + 1, 1.05] + [50.0, 32.0, 40.0] * n_objects + [n_objects]
        self.observation_space = gymnasium.spaces.Box(np.array(low, np.float32),
                                                      np.array(high, np.float32), dtype=np.float32)

    def _observation(self) -> np.ndarray:
        positions = self._qpos.take(self._observed_qpos)
        # mean finger travel (m) / FINGER_TRAVEL (cm per rad): the division by UNIT_M below
        # turns it into rad, as it turns the positions into cm.
        positions[3] = (positions[3] + positions[-1]) / (2 * FINGER_TRAVEL)
        obs = positions.astype(np.float32)
        obs /= UNIT_M  # in float32, by float32(UNIT_M)
        coordinates = iter(obs[4:-1].tolist())  # x, y, z of each box in turn
        obs[-1] = sum([rests_in_blue_area(x, y, z) for x, y, z in zip(coordinates, coordinates, coordinates)])
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco = self._mujoco
        mujoco.mj_resetData(self.model, self.data)
        self._arm_qpos[:] = np.array(GRIPPER_START) * UNIT_M
        self._arm_ctrl[:] = self._arm_qpos
        noise = self.np_random.uniform(-INITIAL_NOISE, INITIAL_NOISE, size=(self.n_objects, 2))
        self._box_qpos[:, :2] = (self._initial_boxes + noise) * UNIT_M
        self._box_qpos[:, 2] = BOX_HALF * UNIT_M
        self._box_qpos[:, 3:] = (1.0, 0.0, 0.0, 0.0)
        mujoco.mj_forward(self.model, self.data)
        return self._observation(), {"is_success": False}

    def step(self, action):
        mujoco, model, data = self._mujoco, self.model, self.data
        # Python floats: the arithmetic numpy does on the action and on three-element arrays, at
        # a fraction of the cost; clipping by comparisons keeps a NaN, as np.minimum does. The
        # move a · UNIT_M has the clipped action's precision, float32 for a float32 action: the
        # product of two float32s is exact in float64, so rounding it gives float32's product.
        action = np.asarray(action)
        (x_low, x_high), (y_low, y_high), (z_low, z_high), (t_low, t_high) = _ACTION_BOUNDS
        ax, ay, az, at = action.tolist()
        ax = x_low if x_low > ax else x_high if x_high < ax else ax
        ay = y_low if y_low > ay else y_high if y_high < ay else ay
        az = z_low if z_low > az else z_high if z_high < az else az
        at = t_low if t_low > at else t_high if t_high < at else at
        if action.dtype.kind == "f" and action.dtype.itemsize <= 4:  # clipped to float32 by numpy
            dx, dy, dz = array("f", (ax * _UNIT_M_SINGLE, ay * _UNIT_M_SINGLE, az * _UNIT_M_SINGLE)).tolist()
        else:
            dx, dy, dz = ax * UNIT_M, ay * UNIT_M, az * UNIT_M
        theta = self._theta_ctrl.item() + at
        self._theta_ctrl[0] = 0.0 if 0.0 > theta else 1.0 if 1.0 < theta else theta
        mujoco.mj_step(model, data, nstep=FINGER_SUBSTEPS)
        (x_low, x_high), (y_low, y_high), (z_low, z_high) = self._arm_limits
        x, y, z = self._arm_qpos.tolist()
        x, y, z = x + dx, y + dy, z + dz
        goal_x = x_low if x_low > x else x_high if x_high < x else x
        goal_y = y_low if y_low > y else y_high if y_high < y else y
        goal_z = z_low if z_low > z else z_high if z_high < z else z
        ctrl = self._arm_ctrl
        start_x, start_y, start_z = ctrl.tolist()
        for f in self._ramp:
            ctrl[0] = start_x + f * (goal_x - start_x)
            ctrl[1] = start_y + f * (goal_y - start_y)
            ctrl[2] = start_z + f * (goal_z - start_z)
            mujoco.mj_step(model, data, nstep=RAMP_CHUNK_SUBSTEPS)
        mujoco.mj_step(model, data, nstep=SETTLE_SUBSTEPS)
        obs = self._observation()
        success = bool(obs[-1] == self.n_objects)
        return obs, float(success), success, False, {"is_success": success}
