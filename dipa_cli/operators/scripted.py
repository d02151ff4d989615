"""Scripted "algorithmic operators" (the paper's heuristic PID-based operator), one per task.

A task's controller is found by the task's name in the ``dipa.controllers`` entry-point group
(``registry.controller_class``), so a plugin task brings its own. Each task's controller splits
an episode into the segments that are the modes of the task's partially automated variant, and
provides two things for them:

- ``finished(segment, state)``: whether the segment is over — a pure function of the state,
  so that a learned mode switch can be judged against what this operator would decide there;
- ``manual_action(segment, state)``: a saturated proportional controller on the current state
  (it corrects whatever a disturbance did; nothing is replayed). The decision to go down for a
  grasp or a release has hysteresis: start lowering only when well aligned, abandon only when
  clearly off. This memory is the one piece of state kept between steps, and it shapes
  actions only, never the mode switches;
- ``derive_memory(segment, state)``: that memory as the state alone implies it, for
  ``ScriptedOperator.manual_action`` (the "what would you do by hand in mode m here" query of
  the Σ update); False where the state does not determine it.

With partial automation the operator switches modes with ``finished`` and acts in manual modes.
Without it there is one manual mode. A controller that drives the whole task by hand
(``Controller.by_hand``; pick_place's ``operator_style = "manual"``) gives each step's action
as a function of the state, every motion bounded by the pace. Otherwise (pick_place's
``"pa_segments"``, reach) the operator walks the same segments itself, with a counter of its
own, and gives in the segments that are automatic under PA exactly the automatic action.
"""

from __future__ import annotations

import abc

import numpy as np

from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import controller_class
from dipa_cli.tasks import pick_place, reach


class Controller(abc.ABC):
    """What ``ScriptedOperator`` drives: one task's segments (the modes of its partially
    automated variant), built from that variant with ``Controller(task)``."""

    segment: int | None
    """The segment ``start`` last began."""

    @abc.abstractmethod
    def start(self, segment: int) -> None:
        """Begin ``segment``: reset whatever memory the controller keeps."""

    @abc.abstractmethod
    def finished(self, segment: int, state: np.ndarray) -> bool:
        """Whether ``segment`` is over at ``state``: a pure function of the state."""

    @abc.abstractmethod
    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        """The clean action in manual ``segment`` at ``state`` (float32, shape (A,))."""

    @abc.abstractmethod
    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """Start ``segment`` with the memory the state alone implies; False where it does not."""

    drives_by_hand: bool = False
    """Without partial automation, ``by_hand`` drives the whole task (no segments)."""
    varies_by_episode: bool = False
    """``start_episode`` draws something ``by_hand`` depends on that the state does not show."""

    def start_episode(self, rng: np.random.Generator) -> None:
        """Draw what varies from one episode to the next (nothing, unless ``varies_by_episode``)."""

    def by_hand(self, state: np.ndarray) -> np.ndarray:
        """The clean action at ``state`` of a person doing the whole task by hand: a pure
        function of the state. Only where ``drives_by_hand``."""
        raise NotImplementedError


def _saturated(gain: float, error, limit: float):
    """``gain · error`` clipped to ±``limit``, for one numpy scalar (as ``np.clip`` would; by
    comparisons, at a fraction of ``min``'s and ``max``'s cost)."""
    value = gain * error
    return -limit if -limit > value else limit if limit < value else value


def _larger(a, b):
    """``np.max((a, b))`` of two numpy scalars: NaN if either is."""
    return a if a >= b or a != a else b


class PickPlaceController(Controller):
    """Segments 0 move left & open, 1 reach, 2 move up-right & close, 3 place. Lengths in cm.

    The object to move is always the lowest-numbered one not yet resting in the blue area, and
    it goes to ``task.targets[i]``. The state is read as numpy scalars, so every comparison and
    difference is made at the state's precision, as numpy makes it on arrays.
    """

    GAIN = 0.7
    # The most a manual action moves the gripper along any axis, by the task's pace: 5 cm/s, a
    # careful person's speed with a joystick, makes episodes of the paper's length (100 to 145
    # steps per box); 30 cm/s makes them about three times shorter.
    MAX_STEP = {"paper": 0.5, "fast": 3.0}
    HOVER_Z = 7.0          # fingertips 3 cm above the box tops
    CLEAR_Z = 5.0          # below this, a long sideways move could push a box: rise first
    GRASP_Z = 1.5          # fingertips 1.5 cm above the floor, 2.5 cm up the box's sides
    RELEASE_BOTTOM = 0.5   # box bottom height at which it is let go
    CARRY_Z = 6.0
    # Start lowering once the misalignment (max of |dx|, |dy|) is within the switch tolerance,
    # abandon (rise again) only at twice that: without the band, 9 of 20 episodes succeed at
    # σ = 2 cm per step instead of 17 (N = 2).
    REACH_LOWER, REACH_ABANDON = 1.0, 2.0
    PLACE_LOWER, PLACE_ABANDON = 1.5, 3.0
    ARRIVED_X = 2.5        # half a mode-0 step: the gripper is over the object's X
    GRASP_TOLERANCE = (1.0, 1.2, 2.5)  # |dx|, |dy| to the box and fingertip height at the switch
    RELEASE_XY, RELEASE_BOTTOM_MAX = 1.5, 1.0
    OPEN_THETA = 0.9
    HELD_THETA = (0.15, 0.6)  # the fingers stopped by a box (≈ 0.33), not closed on nothing (0)

    # By hand (operator_style "manual"): θ moves at most this much per step; at the paper's pace
    # about as fast as a finger moves (0.3 cm per step).
    THETA_RATE = {"paper": 0.1, "fast": 0.5}
    GRIP_THETA = (0.15, 0.4)  # the fingers on a box (≈ 0.33), not still closing towards it
    LIFT_BOTTOM = 2.0         # lift the box this high before carrying it sideways

    def __init__(self, task: pick_place.PickPlaceTask):
        self.task = task
        self.segment: int | None = None
        self.drives_by_hand = task.operator_style == "manual"
        self.varies_by_episode = self.drives_by_hand and task.operator_heights == "varied"
        self.hover_z, self.carry_z = self.HOVER_Z, self.CARRY_Z
        """The heights ``by_hand`` hovers and carries at in this episode."""
        self._lowering = False
        self._targets = [tuple(target) for target in task.targets]
        first = task.state_names.index("object0.x")  # each box's x, y, z follow in the state
        self._box_slots = range(first, first + 3 * task.n_objects, 3)

    def start(self, segment: int) -> None:
        self.segment = segment
        self._lowering = False

    def _current(self, state: np.ndarray) -> int | None:
        for i, slot in enumerate(self._box_slots):
            if not pick_place.rests_in_blue_area(state[slot], state[slot + 1], state[slot + 2]):
                return i
        return None

    def _box(self, state: np.ndarray, i: int) -> tuple:
        slot = self._box_slots[i]
        return state[slot], state[slot + 1], state[slot + 2]

    def _holds(self, gripper: tuple, box: tuple) -> bool:
        (gx, gy, gz, theta), (bx, by, bz) = gripper, box
        lo, hi = self.HELD_THETA
        return bool(lo <= theta <= hi and abs(bx - gx) < 2.5 and abs(by - gy) < 2.5
                    and -2.0 <= bz - gz <= 3.0)

    def finished(self, segment: int, state: np.ndarray) -> bool:
        gripper = gx, gy, gz, theta = tuple(state[:4])
        if segment == 2:
            return bool(gx > self.task.threshold_x)
        current = self._current(state)
        if current is None:
            return False
        box = bx, by, bz = self._box(state, current)
        if segment == 0:
            return bool(gx <= bx + self.ARRIVED_X and theta >= self.OPEN_THETA)
        if segment == 1:
            dx, dy, z = self.GRASP_TOLERANCE
            return bool(abs(bx - gx) < dx and abs(by - gy) < dy and gz <= z and theta >= self.OPEN_THETA)
        # Segment 3 ends with the box low over its target, or at once if there is no box to
        # place (a missed grasp), so that the cycle comes round to a new reach.
        tx, ty = self._targets[current]
        over_target = (abs(tx - bx) < self.RELEASE_XY and abs(ty - by) < self.RELEASE_XY
                       and bz - pick_place.BOX_HALF <= self.RELEASE_BOTTOM_MAX)
        return bool(over_target or not self._holds(gripper, box))

    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        action = np.zeros(4, np.float32)
        current = self._current(state)
        if current is None:
            return action
        gx, gy, gz, _ = state[:4]
        bx, by, bz = self._box(state, current)
        if segment == 1:
            ex, ey = bx - gx, by - gy
            misalignment = _larger(abs(ex), abs(ey))
            self._update_lowering(misalignment, self.REACH_LOWER, self.REACH_ABANDON)
            z_goal = self.GRASP_Z if self._lowering else self.HOVER_Z
            if misalignment > 2 * self.ARRIVED_X and gz < self.CLEAR_Z:
                ex = ey = 0.0
            action[3] = 1.0  # keep open
        else:
            tx, ty = self._targets[current]
            ex, ey = tx - bx, ty - by
            self._update_lowering(_larger(abs(ex), abs(ey)), self.PLACE_LOWER, self.PLACE_ABANDON)
            if self._lowering:
                z_goal = gz + self.RELEASE_BOTTOM - (bz - pick_place.BOX_HALF)
            else:
                z_goal = self.CARRY_Z if self.CARRY_Z > gz else gz  # max(gz, CARRY_Z)
            action[3] = -1.0  # keep squeezing
        limit = self.MAX_STEP[self.task.pace]
        action[0] = _saturated(self.GAIN, ex, limit)
        action[1] = _saturated(self.GAIN, ey, limit)
        action[2] = _saturated(self.GAIN, z_goal - gz, limit)
        return action

    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """The lowering decision as at the segment's first step (not lowering), which
        ``manual_action`` then updates from the state: lowering iff aligned within the lower
        tolerance now. ``act`` has this memory at every step of an undisturbed episode, where
        the misalignment, once below the lower tolerance, does not grow back into the band;
        only a disturbance pushing the gripper back into the band makes them differ."""
        self.start(segment)
        return True

    def start_episode(self, rng: np.random.Generator) -> None:
        if self.varies_by_episode:
            self.hover_z, self.carry_z = (float(h) for h in rng.uniform(*pick_place.VARIED_HEIGHTS, size=2))

    def by_hand(self, state: np.ndarray) -> np.ndarray:
        """The whole task by hand, decided from the state alone, in the first of these cases:

        1. the box is low over its target: open in place (release);
        2. the fingers hold it: squeeze, lift it straight up to ``LIFT_BOTTOM``, then carry it
           at ``carry_z`` and lower it once aligned with its target;
        3. the fingertips are low around it: close in place (no motion); closed on nothing,
           rise without opening (so as not to close again at once);
        4. otherwise reach: open, rise clear before a long sideways move, hover and go down
           once aligned and open.

        Each axis moves by a saturated proportional step of at most ``MAX_STEP``, θ by at most
        ``THETA_RATE``, and no decision keeps memory (no segment counter, no hysteresis).
        Where ``manual_action``'s controller has a hysteresis band for going down (lower
        within one tolerance, abandon beyond another), this one holds its height inside the
        band: the position, which the state shows, keeps what the memory kept (without it,
        1 in 4 episodes fails at σ = 5 mm per step, N = 1).
        A descent's speed grows from 0 at the alignment tolerance to ``MAX_STEP`` when aligned,
        so that the label is continuous in the state where the descent begins; undisturbed, it
        changes between steps by at most ``MAX_STEP`` per axis. What the state
        does not show is the env's θ target, which accumulates the Δθ: a release starts to
        open the fingers only once the target has climbed back to the held opening (about 3
        steps), over which state and action stay alike.
        """
        action = np.zeros(4, np.float32)
        current = self._current(state)
        if current is None:
            return action
        gx, gy, gz, theta = tuple(state[:4])
        bx, by, bz = self._box(state, current)
        rate, limit = self.THETA_RATE[self.task.pace], self.MAX_STEP[self.task.pace]
        z_limit = limit
        tx, ty = self._targets[current]
        bottom = bz - pick_place.BOX_HALF
        over_target = (abs(tx - bx) < self.RELEASE_XY and abs(ty - by) < self.RELEASE_XY
                       and bottom <= self.RELEASE_BOTTOM_MAX)
        lo, hi = self.GRIP_THETA
        between = abs(bx - gx) < 2.5 and abs(by - gy) < 2.5 and -2.0 <= bz - gz <= 3.0
        if over_target:
            ex = ey = 0.0
            z_goal, action[3] = gz, rate
        elif between and lo <= theta <= hi:
            ex, ey = tx - bx, ty - by
            misalignment = _larger(abs(ex), abs(ey))
            if misalignment < self.PLACE_LOWER:
                z_goal = gz + self.RELEASE_BOTTOM - bottom
                z_limit = limit * (1 - misalignment / self.PLACE_LOWER)
            elif misalignment < self.PLACE_ABANDON:
                z_goal = gz
            else:
                z_goal = self.carry_z
                if bottom < self.LIFT_BOTTOM:
                    ex = ey = 0.0
            action[3] = -rate
        else:
            ex, ey = bx - gx, by - gy
            misalignment = _larger(abs(ex), abs(ey))
            dx, dy, grasp_z = self.GRASP_TOLERANCE
            if abs(ex) < dx and abs(ey) < dy and gz <= grasp_z:
                ex = ey = 0.0
                if theta >= lo:
                    z_goal, action[3] = gz, -rate
                else:
                    z_goal = self.hover_z
            else:
                z_goal = self.hover_z
                if theta < self.OPEN_THETA:
                    action[3] = rate
                elif misalignment < self.REACH_LOWER:
                    z_goal = self.GRASP_Z
                    z_limit = limit * (1 - misalignment / self.REACH_LOWER)
                elif misalignment < self.REACH_ABANDON and gz < self.hover_z:
                    z_goal = gz
                if misalignment > 2 * self.ARRIVED_X and gz < self.CLEAR_Z:
                    ex = ey = 0.0
        action[0] = _saturated(self.GAIN, ex, limit)
        action[1] = _saturated(self.GAIN, ey, limit)
        action[2] = _saturated(self.GAIN, z_goal - gz, z_limit)
        return action

    def _update_lowering(self, misalignment: float, lower_below: float, abandon_above: float) -> None:
        if misalignment < lower_below:
            self._lowering = True
        elif misalignment > abandon_above:
            self._lowering = False


class ReachController(Controller):
    """Segments 0 reach (hover over the button), 1 press. Lengths in cm."""

    GAIN, MAX_STEP = 0.6, 2.0
    HOVER_Z = 5.0
    OVER_BUTTON = 1.0      # XY distance at which to press
    PRESS_FROM_Z = 3.0
    MISSED_Z = 0.8         # below the button's top: the press came down beside it

    def __init__(self, task: reach.ReachTask):
        self.task = task
        self.segment: int | None = None

    def start(self, segment: int) -> None:
        self.segment = segment

    def finished(self, segment: int, state: np.ndarray) -> bool:
        if segment == 0:
            return bool(np.linalg.norm(state[3:5] - state[0:2]) < self.OVER_BUTTON
                        and state[2] >= self.PRESS_FROM_Z)
        return bool(state[2] <= self.MISSED_Z)

    def derive_memory(self, segment: int, state: np.ndarray) -> bool:
        """Nothing to derive: this controller keeps no memory."""
        self.start(segment)
        return True

    def manual_action(self, segment: int, state: np.ndarray) -> np.ndarray:
        error = np.array([state[3] - state[0], state[4] - state[1], self.HOVER_Z - state[2]])
        return np.clip(self.GAIN * error, -self.MAX_STEP, self.MAX_STEP).astype(np.float32)


class ScriptedOperator(Operator):
    """The algorithmic operator of ``task`` (its registered ``Controller``); see the module docstring.

    ``next_mode`` depends only on (state, mode), and so does ``manual_action`` (a fresh
    controller per query, its memory derived from the state). Without partial automation ``act``
    is the controller's ``by_hand`` where it drives by hand, a function of the state; else it
    tracks the segment itself, so it must be called once per step, in order, after ``reset``.
    """

    kind = "scripted"

    def __init__(self, task, *, operator_id: str | None = None):
        self._controller_class = controller_class(task.name)
        super().__init__(task, operator_id=operator_id)
        self._segments = (task if task.partial_automation
                          else type(task)(**{**task.config, "partial_automation": True}))
        self._controller = self._controller_class(self._segments)
        self._segment = self._segments.cycle[0]
        self._partial_automation = task.partial_automation
        self._by_hand = not task.partial_automation and self._controller.drives_by_hand
        self._manual_segments = [m.manual for m in self._segments.modes]

    def reset(self, state: np.ndarray, *, rng: np.random.Generator) -> None:
        self._segment = self._segments.cycle[0]
        self._controller.start(self._segment)
        if self._by_hand:
            self._controller.start_episode(rng)

    def next_mode(self, state: np.ndarray, mode: int) -> int:
        if not self._partial_automation:
            return mode
        return self.task.next_mode(mode) if self._controller.finished(mode, state) else mode

    def act(self, state: np.ndarray, mode: int) -> np.ndarray:
        if self._by_hand:
            return self._controller.by_hand(state)
        if self._partial_automation:
            segment = mode
        else:
            if self._controller.finished(self._segment, state):
                self._segment = self._segments.next_mode(self._segment)
            segment = self._segment
        if segment != self._controller.segment:
            self._controller.start(segment)
        if self._manual_segments[segment]:
            return self._controller.manual_action(segment, state)
        return self._segments.auto_action(segment, state)

    def manual_action(self, state: np.ndarray, mode: int) -> np.ndarray | None:
        """The controller's action in manual ``mode`` at ``state`` with its memory derived from
        the state (the controllers' ``derive_memory``), or None where the state does not
        determine that memory. Without partial automation: the action by hand where the
        controller drives by hand (a function of the state) with heights that do not vary by
        episode, else None, since which segment the operator walks, or at which heights, is
        memory of the episode."""
        if self._by_hand:
            if self._controller.varies_by_episode:
                return None  # the episode's heights are not in the state
            return self._controller_class(self._segments).by_hand(state)
        if not self.task.partial_automation:
            return None
        if not self.task.is_manual(mode):
            raise ValueError(f"mode {mode} ({self.task.modes[mode].name}) is automatic")
        controller = self._controller_class(self._segments)
        if not controller.derive_memory(mode, state):
            return None
        return controller.manual_action(mode, state)
