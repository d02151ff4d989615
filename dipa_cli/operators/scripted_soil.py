"""Scripted operators of the soil tasks, dispatched to by ``scripted.ScriptedOperator``.

Both tasks dig the same way (``Excavation``); each task's controller adds its other segments.
The controllers follow ``scripted.py``'s interface: ``finished(segment, state)`` is a pure
function of the state (the mode switches), ``manual_action(segment, state)`` a saturated
proportional controller on the state, ``start(segment)`` clears the little memory the
actions keep (the excavation's phase and planned stroke, the planned drop point and whether
the tipping has begun), and ``derive_memory(segment, state)`` sets that memory from the state
alone. The one piece the state cannot tell is a stroke's plan, fixed when the stroke began from
a pile top the stroke then cuts away: in a state that may be mid-stroke ``derive_memory`` says
False and the operator does not answer the query.

Lengths in m, angles in rad, actions in m/s and rad/s.
"""

from __future__ import annotations

import numpy as np

from dipa_cli.tasks import soil_fill, soil_flatten
from dipa_cli.tasks.soil_env import COMMON_STATE

X, Y, Z, THETA, LOAD, PILE_X, PILE_Y, PILE_HEIGHT = (COMMON_STATE.index(name) for name in (
    "bucket.x", "bucket.y", "bucket.z", "bucket.theta", "bucket.load", "pile.x", "pile.y", "pile.height"))
EMPTY = 0.02
"""A bucket holding less than this share of its capacity has dumped its load."""


def _toward(goal, now, gain: float, limit: float) -> np.ndarray:
    return np.clip(gain * (np.asarray(goal) - np.asarray(now)), -limit, limit)


class Excavation:
    """One stroke through the pile's highest point: approach its +X side at travel height with
    the bucket at the dig angle, lower the edge ``depth`` below the top (not below ``floor``),
    pull it ``stroke`` along −X, then curl to the carry angle and rise to travel height.

    The stroke is planned when it begins and then kept, so that it does not chase a highest
    point that its own cut moves. A stroke that ends with less than ``min_load`` is followed by
    another; ending the mode with enough is the task controller's ``finished``. A lift that
    finds the bucket emptied (dumped while the operator was not acting, in an automatic mode)
    starts a new dig: the phase follows from the state whether or not ``start`` was called.
    """

    ALIGNED = 0.03       # XY error (m) at which the approach ends
    LOWERED = 0.02       # the edge this close above the cut height starts pulling
    ANGLE_TOLERANCE = 0.02
    HEIGHT_TOLERANCE = 0.03
    FULL = 0.95          # a stroke ends early with the bucket this full

    def __init__(self, *, depth: float, floor: float, stroke: float, stroke_speed: float, dig_angle: float,
                 carry_angle: float, min_load: float, gain: float, speed: float, angle_speed: float):
        self.depth, self.floor, self.stroke, self.stroke_speed = depth, floor, stroke, stroke_speed
        self.dig_angle, self.carry_angle, self.min_load = dig_angle, carry_angle, min_load
        self.gain, self.speed, self.angle_speed = gain, speed, angle_speed
        self.start()

    def start(self) -> None:
        self.phase = "approach"
        self._plan: tuple[float, float, float] | None = None

    def derive_phase(self, state: np.ndarray, travel_z: float) -> bool:
        """The phase from the state alone: False in a state that may be mid-stroke (the bucket
        at the dig angle and below travel height, or over the stroke's start), whose plan is not
        in the state; otherwise lifting when the bucket holds at least ``min_load`` and
        approaching when it does not — what ``action`` does in every such state of an
        undisturbed episode (an approach begins with less than ``min_load``, a lift that finds
        less turns into one)."""
        self.start()
        at_dig_angle = abs(state[THETA] - self.dig_angle) < self.ANGLE_TOLERANCE
        over_start = max(abs(state[PILE_X] + self.stroke / 2 - state[X]),
                         abs(state[PILE_Y] - state[Y])) < self.ALIGNED
        if at_dig_angle and (state[Z] < travel_z - self.HEIGHT_TOLERANCE or over_start):
            return False
        if state[LOAD] >= self.min_load:
            self.phase = "lift"
        return True

    def carrying(self, state: np.ndarray, travel_z: float) -> bool:
        """Curled, at travel height and holding at least ``min_load``: the dig is over."""
        return bool(state[LOAD] >= self.min_load and state[THETA] >= self.carry_angle - self.ANGLE_TOLERANCE
                    and state[Z] >= travel_z - self.HEIGHT_TOLERANCE)

    def action(self, state: np.ndarray, travel_z: float) -> np.ndarray:
        x, y, z, theta = state[X], state[Y], state[Z], state[THETA]
        action = np.zeros(4, np.float32)
        if self.phase == "lift" and state[LOAD] < self.min_load:
            self.start()
        if self.phase == "approach":
            goal = (state[PILE_X] + self.stroke / 2, state[PILE_Y], travel_z)
            action[:3] = _toward(goal, (x, y, z), self.gain, self.speed)
            action[3] = _toward(self.dig_angle, theta, self.gain, self.angle_speed)
            if (max(abs(goal[0] - x), abs(goal[1] - y)) < self.ALIGNED
                    and abs(self.dig_angle - theta) < self.ANGLE_TOLERANCE):
                cut_z = max(state[PILE_HEIGHT] - self.depth, self.floor)
                self._plan = (goal[0] - self.stroke, goal[1], cut_z)
                self.phase = "stroke"
        elif self.phase == "stroke":
            end_x, plan_y, cut_z = self._plan
            action[1:3] = _toward((plan_y, cut_z), (y, z), self.gain, self.speed)
            action[3] = _toward(self.dig_angle, theta, self.gain, self.angle_speed)
            if z <= cut_z + self.LOWERED:
                action[0] = _toward(end_x, x, self.gain, self.stroke_speed)
            if x <= end_x + self.ALIGNED or state[LOAD] >= self.FULL:
                self.phase = "lift"
        else:
            action[2] = _toward(travel_z, z, self.gain, self.speed)
            action[3] = _toward(self.carry_angle, theta, self.gain, self.angle_speed)
        return action


class SoilFlattenController:
    """Segments 0 excavate (``Excavation``), 1 dump (automatic; over once the bucket is empty)."""

    CLEARANCE = 0.10     # travel height above the pile's top
    MIN_LOAD = 0.5

    def __init__(self, task: soil_flatten.SoilFlattenTask):
        self.task = task
        self.segment: int | None = None
        self._excavation = Excavation(depth=0.15, floor=soil_flatten.TARGET_HEIGHT - 0.05, stroke=0.4,
                                      stroke_speed=0.3, dig_angle=0.1, carry_angle=0.25, min_load=self.MIN_LOAD,
                                      gain=4.0, speed=1.0, angle_speed=0.4)

    def start(self, segment: int) -> None:
        self.segment = segment
        self._excavation.start()

    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """Excavation, the one manual segment: ``Excavation.derive_phase``."""
        self.start(segment)
        return self._excavation.derive_phase(state, self._travel_z(state))

    def _travel_z(self, state: np.ndarray) -> float:
        return float(state[PILE_HEIGHT] + self.CLEARANCE)

    def finished(self, segment: int, state: np.ndarray) -> bool:
        if segment == 0:
            return self._excavation.carrying(state, self._travel_z(state))
        return bool(state[LOAD] < EMPTY)

    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        return self._excavation.action(state, self._travel_z(state))


class SoilFillController:
    """Segments 0 excavate (``Excavation``), 1 move left (automatic; over above the dump area's
    near edge), 2 drop, 3 move right (automatic; over back at the pile's side).

    The drop goes where the dump area is emptiest: the block whose 3 × 3 neighbourhood of
    blocks lacks the most occupancy (blocks beyond the area count as full), chosen when the
    segment begins. The bucket is tilted to the brink of spilling on the way and tipped out
    once over the block, with the same kind of hysteresis as the pick-and-place grasp.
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

    def __init__(self, task: soil_fill.SoilFillTask):
        self.task = task
        self.segment: int | None = None
        self._excavation = Excavation(depth=0.03, floor=0.0, stroke=0.10, stroke_speed=0.1, dig_angle=0.5,
                                      carry_angle=0.8, min_load=self.MIN_LOAD, gain=self.GAIN, speed=self.SPEED,
                                      angle_speed=self.ANGLE_SPEED)
        self._centres = soil_fill.block_centres()
        self._drop_at: np.ndarray | None = None
        self._tipping = False

    def start(self, segment: int) -> None:
        self.segment = segment
        self._excavation.start()
        self._drop_at = None
        self._tipping = False

    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """Excavation: ``Excavation.derive_phase``. Drop: a bucket tilted below the brink has
        begun tipping — only a tipping operator takes it there — over the block nearest to it
        (the one it was aligned with, blocks being 4 cm apart and the tipping starting within
        1 cm); otherwise the drop is still to come, at ``drop_point`` of the state as on
        entering the segment (no soil has fallen since, so the occupancy is unchanged)."""
        self.start(segment)
        if segment == 0:
            return self._excavation.derive_phase(state, self.CARRY_Z)
        if state[THETA] < self.BRINK_ANGLE - self.ANGLE_TOLERANCE:
            centres = self._centres.reshape(-1, 2)
            self._drop_at = centres[np.argmin(np.linalg.norm(centres - state[[X, Y]], axis=1))]
            self._tipping = True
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

    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        if segment == 0:
            return self._excavation.action(state, self.CARRY_Z)
        if self._drop_at is None:
            self._drop_at = self.drop_point(state)
        action = np.zeros(4, np.float32)
        error = self._drop_at - state[[X, Y]]
        action[:2] = _toward(self._drop_at, state[[X, Y]], self.GAIN, self.SPEED)
        action[2] = _toward(self.CARRY_Z, state[Z], self.GAIN, self.SPEED)
        misalignment = np.max(np.abs(error))
        if misalignment < self.DROP_ALIGNED:
            self._tipping = True
        elif misalignment > self.DROP_ABANDON:
            self._tipping = False
        angle = self.TIPPED_ANGLE if self._tipping else self.BRINK_ANGLE
        action[3] = _toward(angle, state[THETA], self.GAIN, self.ANGLE_SPEED)
        return action
