"""Scripted operators of the soil tasks, driven by ``scripted.ScriptedOperator``.

Both tasks dig the same way (``Excavation``); each task's controller adds its other segments.
The controllers follow ``scripted.py``'s interface: ``finished(segment, state)`` is a pure
function of the state (the mode switches), and so is ``manual_action(segment, state)``, a
saturated proportional controller on the state whose phase (approach, lower, stroke, lift; on
the way to the drop point or tipping) is itself decided from the state at every step
(``phase``). The controllers keep no memory between steps: ``start(segment)`` only notes the
segment, and ``derive_memory`` has nothing to derive.

Lengths in m, angles in rad, actions in m/s and rad/s.
"""

from __future__ import annotations

import numpy as np

from dipa_cli.operators.scripted import Controller
from dipa_cli.tasks import soil_fill, soil_flatten
from dipa_cli.tasks.soil_env import COMMON_STATE, SoilSite

X, Y, Z, THETA, LOAD, PILE_X, PILE_Y, PILE_HEIGHT, AHEAD = (COMMON_STATE.index(name) for name in (
    "bucket.x", "bucket.y", "bucket.z", "bucket.theta", "bucket.load", "pile.x", "pile.y", "pile.height",
    "ahead.height"))
EMPTY = 0.02
"""A bucket holding less than this share of its capacity has dumped its load."""


def _toward(goal, now, gain: float, limit: float) -> np.ndarray:
    return np.clip(gain * (np.asarray(goal) - np.asarray(now)), -limit, limit)


class Excavation:
    """Strokes along −X through the pile's highest point, each step's phase decided from the state.

    With *soil ahead* meaning that the strip the bucket cuts next (``ahead.height``) stands at
    least ``min_cut`` above ``floor`` and the bucket is not at the −X end of its reach, and *in
    the soil* that it also stands at least ``min_cut`` above the edge:

    - **lift** when the bucket is ``FULL``, or holds at least ``min_load`` and is not in the
      soil: curl to the carry angle and rise to travel height;
    - **stroke** when in the soil: hold the edge ``depth`` below the soil ahead (not below
      ``floor``) at the dig angle, and pull along −X once the edge is within ``LOWERED`` of that
      height. The stroke follows the pile's profile, so it does not chase a highest point its own
      cut moves; it ends where no soil is left ahead or the bucket fills;
    - **lower** the edge to that height, with soil ahead, when the bucket is over the stroke's
      start (within ``aligned``, at the dig angle), or still near it (within twice ``aligned``)
      below travel height — the hysteresis of the pick-and-place grasp, kept in the observed
      height rather than in memory — or when its edge is less than ``HEIGHT_TOLERANCE`` above
      the soil ahead (pushed out of it mid-stroke: it goes back down where it is);
    - **approach** otherwise: to the stroke's start, one footprint length on the +X side of the
      highest point (so that the strip ahead covers it), at travel height and the dig angle,
      rising first when below travel height so as not to drag through the soil.

    The lift aims ``lift_past`` (height, angle) beyond travel height and the carry angle, which
    ``carrying`` tests (default: at them).
    """

    LOWERED = 0.02       # the edge this close above the cut height pulls
    ANGLE_TOLERANCE = 0.02
    HEIGHT_TOLERANCE = 0.03
    REACH_TOLERANCE = 0.01
    FULL = 0.95          # the bucket this full lifts whatever the soil ahead

    def __init__(self, site: SoilSite, *, aligned: float, depth: float, floor: float, min_cut: float,
                 stroke_speed: float, dig_angle: float, carry_angle: float, min_load: float, gain: float,
                 speed: float, angle_speed: float, lift_past: tuple[float, float] = (0.0, 0.0)):
        self.length, self.aligned = site.bucket.length, aligned
        self.reach = np.array(site.limits[:2])
        self.depth, self.floor, self.min_cut, self.stroke_speed = depth, floor, min_cut, stroke_speed
        self.dig_angle, self.carry_angle, self.min_load = dig_angle, carry_angle, min_load
        self.gain, self.speed, self.angle_speed = gain, speed, angle_speed
        self.lift_past = lift_past

    def start_point(self, state: np.ndarray) -> np.ndarray:
        """X, Y where a stroke through the highest point begins, within the reach."""
        return np.clip((state[PILE_X] + self.length, state[PILE_Y]), self.reach[:, 0], self.reach[:, 1])

    def cut_height(self, state: np.ndarray) -> float:
        return max(float(state[AHEAD]) - self.depth, self.floor)

    def phase(self, state: np.ndarray, travel_z: float) -> str:
        """"lift", "stroke", "lower" or "approach" at ``state``; see the class docstring."""
        soil_ahead = (state[AHEAD] >= self.floor + self.min_cut
                      and state[X] > self.reach[0, 0] + self.REACH_TOLERANCE)
        in_soil = soil_ahead and state[AHEAD] - state[Z] >= self.min_cut
        if state[LOAD] >= self.FULL or (state[LOAD] >= self.min_load and not in_soil):
            return "lift"
        if in_soil:
            return "stroke"
        if soil_ahead:
            misalignment = np.max(np.abs(self.start_point(state) - state[[X, Y]]))
            over_start = misalignment < self.aligned and abs(self.dig_angle - state[THETA]) < self.ANGLE_TOLERANCE
            near_start = misalignment < 2 * self.aligned and state[Z] < travel_z - self.HEIGHT_TOLERANCE
            if over_start or near_start or state[Z] < state[AHEAD] + self.HEIGHT_TOLERANCE:
                return "lower"
        return "approach"

    def carrying(self, state: np.ndarray, travel_z: float) -> bool:
        """Curled, at travel height and holding at least ``min_load``: the dig is over."""
        return bool(state[LOAD] >= self.min_load and state[THETA] >= self.carry_angle - self.ANGLE_TOLERANCE
                    and state[Z] >= travel_z - self.HEIGHT_TOLERANCE)

    def action(self, state: np.ndarray, travel_z: float) -> np.ndarray:
        xy, z, theta = state[[X, Y]], state[Z], state[THETA]
        action = np.zeros(4, np.float32)
        phase = self.phase(state, travel_z)
        if phase == "lift":
            action[2] = _toward(travel_z + self.lift_past[0], z, self.gain, self.speed)
            action[3] = _toward(self.carry_angle + self.lift_past[1], theta, self.gain, self.angle_speed)
            return action
        action[3] = _toward(self.dig_angle, theta, self.gain, self.angle_speed)
        if phase == "stroke":
            cut_z = self.cut_height(state)
            action[2] = _toward(cut_z, z, self.gain, self.speed)
            if z <= cut_z + self.LOWERED:
                action[0] = -self.stroke_speed
            return action
        start = self.start_point(state)
        if phase == "lower":
            if np.max(np.abs(start - xy)) < 2 * self.aligned:
                action[:2] = _toward(start, xy, self.gain, self.speed)
            action[2] = _toward(self.cut_height(state), z, self.gain, self.speed)
            return action
        if z >= travel_z - self.HEIGHT_TOLERANCE:
            action[:2] = _toward(start, xy, self.gain, self.speed)
        action[2] = _toward(travel_z, z, self.gain, self.speed)
        return action


class SoilFlattenController(Controller):
    """Segments 0 excavate (``Excavation``), 1 dump (automatic; over once the bucket is empty)."""

    CLEARANCE = 0.10     # travel height above the pile's top
    MIN_LOAD = 0.5

    def __init__(self, task: soil_flatten.SoilFlattenTask):
        self.task = task
        self.segment: int | None = None
        self._excavation = Excavation(soil_flatten.SITE, aligned=0.05, depth=0.15,
                                      floor=soil_flatten.TARGET_HEIGHT - 0.05, min_cut=0.025, stroke_speed=0.3,
                                      dig_angle=0.1, carry_angle=0.25, min_load=self.MIN_LOAD, gain=4.0, speed=1.0,
                                      angle_speed=0.4)

    def start(self, segment: int) -> None:
        self.segment = segment

    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """Nothing to derive: the action is a function of the state."""
        self.start(segment)
        return True

    def _travel_z(self, state: np.ndarray) -> float:
        return float(state[PILE_HEIGHT] + self.CLEARANCE)

    def finished(self, segment: int, state: np.ndarray) -> bool:
        if segment == 0:
            return self._excavation.carrying(state, self._travel_z(state))
        return bool(state[LOAD] < EMPTY)

    def phase(self, segment: int, state: np.ndarray) -> str:
        """The manual segment's phase at ``state`` (``Excavation.phase``)."""
        return self._excavation.phase(state, self._travel_z(state))

    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        return self._excavation.action(state, self._travel_z(state))


class SoilFillController(Controller):
    """Segments 0 excavate (``Excavation``), 1 move left (automatic; over above the dump area's
    near edge), 2 drop, 3 move right (automatic; over back at the pile's side).

    The drop goes where the dump area is emptiest: the block whose 3 × 3 neighbourhood of
    blocks lacks the most occupancy (blocks beyond the area count as full). On the way the
    bucket is tilted to the brink of spilling; it tips out once over the block. A bucket tilted
    below the brink has begun tipping — only a tipping operator takes it there — and goes on
    tipping over the block nearest to it unless pushed more than ``DROP_ABANDON`` off it: the
    hysteresis of the pick-and-place grasp, kept in the observed θ rather than in memory.
    """

    CARRY_Z = 0.15
    MIN_LOAD = 0.6
    DROP_FROM_X = soil_fill.DUMP_AREA[0] - 0.06
    PILE_SIDE_X = -0.05
    DROP_ALIGNED, DROP_ABANDON = 0.01, 0.03
    BRINK_ANGLE = soil_fill.BUCKET.hold_angle + 0.05
    TIPPED_ANGLE = soil_fill.BUCKET.empty_angle - 0.1
    GAIN, SPEED, ANGLE_SPEED = 4.0, 0.5, 1.0
    ANGLE_TOLERANCE = 0.02
    LIFT_PAST = (0.05, 0.15)
    """With the task's ``lift_past_carry``: the lift aims at (0.20 m, 0.95 rad), within the joint
    ranges, instead of at the carry pose (0.15 m, 0.8 rad) that it switches within 3 cm and
    0.02 rad of. At the switch the operator then still lifts at 0.32 m/s and 0.68 rad/s, more
    than one standard deviation of its manual actions (0.15 m/s, 0.57 rad/s), instead of at
    0.12 m/s and 0.08 rad/s, the tail of its proportional approach."""

    def __init__(self, task: soil_fill.SoilFillTask):
        self.task = task
        self.segment: int | None = None
        self._excavation = Excavation(soil_fill.SITE, aligned=0.03, depth=0.03, floor=0.0, min_cut=0.005,
                                      stroke_speed=0.1, dig_angle=0.5, carry_angle=0.8, min_load=self.MIN_LOAD,
                                      gain=self.GAIN, speed=self.SPEED, angle_speed=self.ANGLE_SPEED,
                                      lift_past=self.LIFT_PAST if task.lift_past_carry else (0.0, 0.0))
        self._centres = soil_fill.block_centres()

    def start(self, segment: int) -> None:
        self.segment = segment

    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """Nothing to derive: the action is a function of the state."""
        self.start(segment)
        return True

    def finished(self, segment: int, state: np.ndarray) -> bool:
        if segment == 0:
            return self._excavation.carrying(state, self.CARRY_Z)
        if segment == 1:
            return bool(state[X] >= self.DROP_FROM_X)
        if segment == 2:
            return bool(state[LOAD] < EMPTY)
        return bool(state[X] <= self.PILE_SIDE_X)

    def drop_point(self, state: np.ndarray) -> np.ndarray:
        """X, Y of the centre of the block to drop on."""
        lacking = np.pad(1.0 - self.task.occupancy(state), 1)
        n = soil_fill.BLOCKS
        score = sum(lacking[r:r + n, c:c + n] for r in range(3) for c in range(3))
        r, c = np.unravel_index(np.argmax(score), score.shape)
        return self._centres[r, c]

    def _drop(self, state: np.ndarray) -> tuple[np.ndarray, bool]:
        """The point the drop aims at and whether the bucket tips there."""
        if state[THETA] < self.BRINK_ANGLE - self.ANGLE_TOLERANCE:
            centres = self._centres.reshape(-1, 2)
            point = centres[np.argmin(np.linalg.norm(centres - state[[X, Y]], axis=1))]
            return point, bool(np.max(np.abs(point - state[[X, Y]])) <= self.DROP_ABANDON)
        point = self.drop_point(state)
        return point, bool(np.max(np.abs(point - state[[X, Y]])) < self.DROP_ALIGNED)

    def phase(self, segment: int, state: np.ndarray) -> str:
        """The manual segment's phase at ``state``: ``Excavation.phase`` in segment 0, "tip" or
        "to the point" in segment 2."""
        if segment == 0:
            return self._excavation.phase(state, self.CARRY_Z)
        return "tip" if self._drop(state)[1] else "to the point"

    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        if segment == 0:
            return self._excavation.action(state, self.CARRY_Z)
        point, tipping = self._drop(state)
        action = np.zeros(4, np.float32)
        action[:2] = _toward(point, state[[X, Y]], self.GAIN, self.SPEED)
        action[2] = _toward(self.CARRY_Z, state[Z], self.GAIN, self.SPEED)
        angle = self.TIPPED_ANGLE if tipping else self.BRINK_ANGLE
        action[3] = _toward(angle, state[THETA], self.GAIN, self.ANGLE_SPEED)
        return action
