"""A real robot as a dipa task: any LeRobot ``Robot``, with the mode table, cycle, automatic
motions, policy inputs, success rule and safety limits of a task file (``declared``).

The task file adds to a declaration::

    realtime = true          # pace the steps at fps (false: as fast as the robot answers)
    reset_s = 10.0           # after homing, wait this long before each episode (resetting the scene)
    [robot]                  # a LeRobot robot configuration: its registered type and fields
    type = "so101_follower"
    port = "/dev/ttyACM0"
    id = "my_arm"
    [home]                   # optional: where every episode starts, per action name
    "shoulder_lift.pos" = -90.0

A dipa action is the change of the named action features per step. Each step the env sets
each named feature's target to where the robot is (its observation of the same name; the last
target where it observes none) plus the action, the change clipped to ``action.max_step`` and
the target into the workspace ``limits``, sends every action feature to the robot, and reads
the observation; the episode succeeds when the success rule holds. ``close`` disconnects.
lerobot is imported only when an env is made.
"""

from __future__ import annotations

import importlib
import inspect
import math
import pkgutil
import time
from typing import Any, ClassVar

import gymnasium
import numpy as np

from dipa_cli.tasks.base import TaskConfigError
from dipa_cli.tasks.declared import DeclaredTask, _number, _table


def lerobot_config(device: str, options: dict):
    """The LeRobot configuration of a ``"robot"`` or ``"teleoperator"`` from a table with its
    registered ``type`` and fields, as ``lerobot-record --robot.type=... --robot.port=...``
    would build it; third-party ``lerobot_robot_*`` / ``lerobot_teleoperator_*`` packages count."""
    import draccus
    from lerobot.utils.import_utils import register_third_party_plugins

    if device == "robot":
        import lerobot.robots as package
        from lerobot.robots import RobotConfig as base
    else:
        import lerobot.teleoperators as package
        from lerobot.teleoperators import TeleoperatorConfig as base
    if not isinstance(options, dict) or not isinstance(options.get("type"), str):
        raise TaskConfigError(f"the {device} needs a table with its LeRobot type, e.g. type = \"so101_follower\"")
    fields = {k: v for k, v in options.items() if k != "type"}
    kind = options["type"]
    register_third_party_plugins()
    for module in pkgutil.iter_modules(package.__path__):
        if kind in base.get_known_choices():
            break
        try:  # LeRobot registers a config class when its module is imported
            importlib.import_module(f"{package.__name__}.{module.name}")
        except Exception:  # noqa: BLE001 - a device whose own dependencies are missing is not this one
            continue
    if kind not in base.get_known_choices():
        raise TaskConfigError(f"no LeRobot {device} of type {kind!r}; "
                              f"known: {', '.join(sorted(base.get_known_choices()))}")
    try:
        return draccus.decode(base.get_choice_class(kind), fields)
    except (draccus.utils.ParsingError, TypeError, ValueError) as err:
        raise TaskConfigError(f"{device} {kind}: {str(err).splitlines()[0]}") from None


def _check_plain(value, where: str) -> None:
    """Refuse what a dataset's JSON metadata cannot hold: dates, and numbers that are not finite."""
    if isinstance(value, dict):
        for key, item in value.items():
            _check_plain(item, f"{where}.{key}")
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        raise TaskConfigError(f"{where} must be a finite number, got {value}")
    elif not isinstance(value, (str, int, float, bool)):
        raise TaskConfigError(f"{where} must be text, a number, true/false, a list or a table, got {value!r}")


class LeRobotRobotTask(DeclaredTask):
    """A LeRobot robot driven by a task file's declaration; see the module docstring."""

    name = "lerobot_robot"
    requires_limits = True
    single_env = True

    def __init__(self, *, robot: dict, home: dict | None = None, realtime: bool = True, reset_s: float = 0.0,
                 **declaration: Any):
        try:  # load_task binds only this signature; the declaration's parameters are DeclaredTask's
            inspect.signature(DeclaredTask).bind(**declaration)
        except TypeError as err:
            raise TaskConfigError(f"the task file: {err}") from None
        super().__init__(**declaration)
        self.reset_s = _number(reset_s, "reset_s")
        if not 0 <= self.reset_s <= 3600:
            raise TaskConfigError(f"reset_s must be from 0 to 3600 seconds, got {reset_s!r}")
        if not isinstance(robot, dict) or not isinstance(robot.get("type"), str):
            raise TaskConfigError("robot must be a table with the LeRobot robot's type, e.g. type = \"so101_follower\"")
        _check_plain(robot, "robot")
        if not isinstance(realtime, bool):
            raise TaskConfigError(f"realtime must be true or false, got {realtime!r}")
        home = _table(home, "home", set(self.action_names))
        self.home = {name: _number(v, f"home.{name}") for name, v in home.items()}
        for name, value in self.home.items():
            i = self.action_names.index(name)
            if not self.low[i] <= value <= self.high[i]:
                raise TaskConfigError(f"home.{name} = {value} is outside the limits")
        self._config.update(robot=robot, home=home or None, realtime=realtime, reset_s=reset_s or None)

    @property
    def robot_type(self) -> str:
        """The robot's LeRobot type (``robot.type``), as ``lerobot-record`` records it."""
        return self._config["robot"]["type"]

    def make_env(self, render_mode: str | None = None):
        return RobotEnv(self)


class RobotEnv(gymnasium.Env):
    """The robot behind the Gymnasium interface dipa's collection and evaluation use."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, task: LeRobotRobotTask):
        from lerobot.robots import make_robot_from_config

        self.task = task
        try:
            self.robot = make_robot_from_config(lerobot_config("robot", task.config["robot"]))
        except (ValueError, ImportError) as err:
            raise TaskConfigError(f"robot: {str(err).splitlines()[0]}") from None
        observed, commanded = self.robot.observation_features, self.robot.action_features
        missing = [n for n in task.state_names if observed.get(n) is not float]
        if missing:
            raise TaskConfigError(f"robot {self.robot.name} observes no number {missing[0]!r}; it observes "
                                  f"{', '.join(k for k, v in observed.items() if v is float)}")
        missing = [n for n in task.action_names if n not in commanded]
        if missing:
            raise TaskConfigError(f"robot {self.robot.name} takes no action {missing[0]!r}; "
                                  f"it takes {', '.join(commanded)}")
        unknown_start = [n for n in commanded if n not in observed and n not in task.home]
        if unknown_start:
            raise TaskConfigError(f"robot {self.robot.name} does not observe its action {unknown_start[0]!r}: "
                                  f"give it a [home] value")
        self._observed = [n in observed for n in task.action_names]
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (len(task.state_names),), np.float32)
        bound = np.minimum(task.max_step, np.finfo(np.float32).max).astype(np.float32)
        self.action_space = gymnasium.spaces.Box(-bound, bound, dtype=np.float32)
        self._period = 1.0 / task.fps if task.config["realtime"] else 0.0
        self._targets: dict[str, float] = {}
        self._tick = 0.0

    def _observe(self) -> np.ndarray:
        observation = self.robot.get_observation()
        self._last = observation
        state = np.array([observation[n] for n in self.task.state_names], np.float32)
        if not np.all(np.isfinite(state)):
            raise TaskConfigError(f"robot {self.robot.name} observed a value that is not a finite number: "
                                  f"{dict(zip(self.task.state_names, state.tolist()))}")
        return state

    def _send(self, targets: dict[str, float]) -> None:
        sent = self.robot.send_action(targets)  # what the robot's own safety let through
        self._targets = {k: float(v) for k, v in (sent or targets).items()}
        if self._period:
            from lerobot.utils.robot_utils import precise_sleep

            now = time.perf_counter()
            self._tick = max(self._tick + self._period, now)  # a late step does not make the next ones hurry
            precise_sleep(self._tick - now)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if not self.robot.is_connected:
            self.robot.connect()
        self._tick = time.perf_counter()
        self._observe()
        self._targets = {n: float(self._last[n]) if n in self._last else self.task.home[n]
                         for n in self.robot.action_features}
        if self.task.home:  # at most max_step per step, as every other motion
            names = self.task.action_names
            for _ in range(self.task.max_steps):
                here = np.array([self._last.get(n, self._targets[n]) for n in names])
                goal = np.array([self.task.home.get(n, here[i]) for i, n in enumerate(names)])
                if np.all(np.abs(goal - here) <= 1e-6 * np.maximum(1.0, np.abs(goal))):
                    break
                step = np.clip(goal - here, -self.task.max_step, self.task.max_step)
                self._send({**self._targets, **{n: float(here[i] + step[i]) for i, n in enumerate(names)}})
                self._observe()
        if self.task.reset_s:  # a person resets the scene, as lerobot-record's reset period
            time.sleep(self.task.reset_s)
            self._tick = time.perf_counter()
        return self._observe(), {}

    def step(self, action):
        task = self.task
        change = np.clip(np.asarray(action, np.float64), -task.max_step, task.max_step)
        targets = dict(self._targets)
        for i, name in enumerate(task.action_names):
            start = float(self._last[name]) if self._observed[i] else self._targets[name]
            targets[name] = float(np.clip(start + change[i], task.low[i], task.high[i]))
        self._send(targets)
        state = self._observe()
        return state, 0.0, task.succeeded(state), False, {}

    def close(self):
        robot = getattr(self, "robot", None)
        if robot is not None and robot.is_connected:
            robot.disconnect()
