"""A person at any LeRobot ``Teleoperator`` (a leader arm, a gamepad, a keyboard) gives the
manual actions; a key or button advances the mode and another stops everything.

    dipa collect --task-file my_arm.toml --iter 1 --episodes 10 --operator lerobot-teleop \\
        --teleop.type=so101_leader --teleop.port=/dev/ttyACM1 --teleop.id=my_leader \\
        --events.type=keyboard --operator-option switch=n --operator-option stop=q

Each step the teleoperator is read once (``get_action``). With ``absolute`` (a leader arm) its
action names the positions the operator wants, and the manual action is the change from where
the robot is: ``teleop[name] - state[name]``; otherwise (a gamepad's or keyboard's deltas)
it is ``scale * teleop[name]`` (0 where the device leaves the name out); either is clipped to
the env's action space (the task's ``max_step``), so that the recorded action is what ran.
``keys`` maps an action name to the teleoperator's key for it where they differ. The switch,
end and stop inputs are keys of the teleoperator's action, or of a second teleoperator's
(``events``, e.g. ``{"type": "keyboard"}``: LeRobot's keyboard reports the keys held as action
keys); a key counts when it is present and not false. A press of
``switch`` advances the mode once (the cycle's next); ``end`` ends the episode as it is (kept);
``stop`` ends it unrecorded and stops the collection, so the dataset holds every episode
completed before; the collection then disconnects the teleoperators and the robot.
"""

from __future__ import annotations

import numpy as np

from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import OperatorConfigError


def _given(features: dict) -> list[str]:
    """The keys of a teleoperator's action: its ``action_features``, or, where those are a
    dataset feature (``dtype``, ``shape``, ``names``: LeRobot's keyboard end-effector
    teleoperator), its names."""
    if set(features) == {"dtype", "shape", "names"} and isinstance(features["names"], dict):
        return list(features["names"])
    return list(features)


def _pressed(action: dict, key: str | None) -> bool:
    return key is not None and key in action and (action[key] is None or bool(action[key]))


class LeRobotTeleopOperator(Operator):
    """A person at a LeRobot teleoperator, with a switch key and a stop key; see the module docstring."""

    kind = "lerobot-teleop"
    commits_each_episode = True

    def __init__(self, task, *, teleop: dict, switch: str | None = None, stop: str, end: str | None = None,
                 events: dict | None = None, absolute: bool = True, keys: dict | None = None, scale: float = 1.0,
                 operator_id: str | None = None):
        if not isinstance(teleop, dict) or not isinstance(teleop.get("type"), str):
            raise OperatorConfigError("lerobot-teleop needs the teleoperator's LeRobot type: --teleop.type=...")
        super().__init__(task, operator_id=operator_id or f"{self.kind}-{teleop['type']}")
        if task.partial_automation and switch is None:
            raise OperatorConfigError("lerobot-teleop needs a switch key or button (--operator-option switch=KEY) "
                                      "for a task with modes")
        for what, key in (("switch", switch), ("stop", stop), ("end", end)):
            if key is not None and not isinstance(key, str):
                raise OperatorConfigError(f"lerobot-teleop: {what} must be a key name, got {key!r}")
        keys = keys or {}
        if not isinstance(keys, dict) or set(keys) - set(task.action_names):
            raise OperatorConfigError(f"lerobot-teleop: keys maps action names ({', '.join(task.action_names)}) to "
                                      f"teleoperator keys, got {keys!r}")
        if not isinstance(absolute, bool) or type(scale) not in (int, float) or not np.isfinite(scale):
            raise OperatorConfigError("lerobot-teleop: absolute must be true or false and scale a number")
        if absolute:
            unobserved = [n for n in task.action_names if n not in task.state_names]
            if unobserved:
                raise OperatorConfigError(f"lerobot-teleop: absolute actions need {unobserved[0]!r} among the state "
                                          f"names (where the robot is)")
        self._configs = {"teleop": teleop, "events": events}
        self._switch, self._stop, self._end = switch, stop, end
        self._keys = [keys.get(n, n) for n in task.action_names]
        self._state_index = [task.state_names.index(n) for n in task.action_names] if absolute else None
        self._scale = float(scale)
        self._devices: dict = {}
        self._action: dict = {}
        self._held = self._stopping = self._ending = False

    def attach(self, env, *, iteration: int, sigma: np.ndarray) -> None:
        from lerobot.teleoperators import make_teleoperator_from_config

        # what the env will execute at most: the recorded clean action is what ran (ε aside)
        self._low, self._high = env.action_space.low, env.action_space.high

        from dipa_cli.tasks.base import TaskConfigError
        from dipa_cli.tasks.lerobot_robot import lerobot_config

        for role, options in self._configs.items():
            if options is None:
                continue
            try:
                device = make_teleoperator_from_config(lerobot_config("teleoperator", options))
            except TaskConfigError as err:
                raise OperatorConfigError(f"lerobot-teleop {role}: {err}") from None
            except (ValueError, ImportError) as err:
                raise OperatorConfigError(f"lerobot-teleop {role}: {str(err).splitlines()[0]}") from None
            self._devices[role] = device
            device.connect()
            if not device.is_connected:  # LeRobot's keyboard without a desktop session to listen to
                raise OperatorConfigError(f"lerobot-teleop {role}: the {options['type']} teleoperator did not "
                                          f"connect (see LeRobot's log above)")
        given = _given(self._devices["teleop"].action_features)
        missing = [k for k in self._keys if k not in given]
        if missing:
            raise OperatorConfigError(f"lerobot-teleop: the teleoperator gives no {missing[0]!r}; it gives "
                                      f"{', '.join(given)} (map with keys)")

    def close(self) -> None:
        for device in self._devices.values():
            if device.is_connected:
                device.disconnect()
        self._devices = {}

    def reset(self, state: np.ndarray, *, rng: np.random.Generator) -> None:
        self._ending = False

    def next_mode(self, state: np.ndarray, mode: int) -> int:
        self._action = self._devices["teleop"].get_action()
        events = self._devices["events"].get_action() if "events" in self._devices else self._action
        self._stopping = self._stopping or _pressed(events, self._stop)
        self._ending = self._ending or _pressed(events, self._end)
        pressed = _pressed(events, self._switch)
        advance, self._held = pressed and not self._held, pressed  # once per press, not per step held
        return self.task.next_mode(mode) if advance and self.task.partial_automation else mode

    def act(self, state: np.ndarray, mode: int) -> np.ndarray:
        if self._state_index is not None:
            values = np.array([float(self._action[k]) for k in self._keys], np.float64)
            action = values - state[self._state_index]
        else:  # a delta device may leave out what is not moving
            action = self._scale * np.array([float(self._action.get(k) or 0.0) for k in self._keys], np.float64)
        return np.clip(action, self._low, self._high).astype(np.float32)

    def done(self) -> bool:
        return self._stopping or self._ending

    def discarded(self) -> bool:
        return self._stopping

    def stopped(self) -> bool:
        return self._stopping
