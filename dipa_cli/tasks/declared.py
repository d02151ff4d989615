"""A task declared as data: modes, cycle, state and action layout, automatic motions, policy
inputs, a success rule and safety limits, as a task file (TOML) or a labelling rules file
states them. ``DeclaredTask`` has no env of its own (a labelled dataset trains on it);
``lerobot_robot.LeRobotRobotTask`` adds a LeRobot robot to drive.

The options are the file's tables (see docs/robots.md for a full example)::

    fps = 10
    max_steps = 300
    cycle = ["reach", "grasp"]           # mode names; default: the modes in order
    [state]
    robot = ["x.pos", "y.pos"]           # observation.state
    environment = ["cube.x"]             # observation.environment_state (optional)
    [action]
    names = ["x.pos", "y.pos"]           # each step changes these by the action
    units = ["cm", "cm"]                 # optional
    max_step = 1.0                       # largest change per step: a number or one per name
    [limits]
    low = [-20, -20]                     # the workspace, per action name
    high = [20, 20]
    disturbance_fraction = 0.02          # |ε| per step at most this share of (high - low)
    [policy]
    action_inputs = ["x.pos", "cube.x"]  # what the learned action policy sees (default: all)
    mode_inputs = ["x.pos", "cube.x"]    # what the learned mode policy sees (default: all)
    [[modes]]
    name = "reach"
    manual = true
    [[modes]]
    name = "grasp"
    manual = false
    delta = { "gripper.pos" = -1.0 }     # a constant change per step, or
    # target = { "z.pos" = 0.0, "x.pos" = "cube.x" }  # toward a number or a state value
    [[success]]                          # every condition must hold (none: never succeeds)
    name = "z.pos"
    max = 0.5
    [[success]]
    name = "x.pos"
    near = "cube.x"
    within = 1.0
"""

from __future__ import annotations

import math
import shlex
from typing import Any, ClassVar

import numpy as np

from dipa_cli.limits import MAX_MODES, MAX_VECTOR_WIDTH
from dipa_cli.tasks.base import Mode, Task, TaskConfigError


def _shown(value) -> str:
    """``value`` in a one-line message: a list by its length, anything else cut short."""
    return f"a list of {len(value)}" if isinstance(value, list) else repr(value)[:80]


def _names(value, what: str, *, allow_empty: bool = False) -> tuple[str, ...]:
    if not isinstance(value, list) or not (allow_empty or value) or len(value) > MAX_VECTOR_WIDTH:
        raise TaskConfigError(f"{what} must be a list of 1 to {MAX_VECTOR_WIDTH} names, got {_shown(value)}")
    for name in value:
        if not (isinstance(name, str) and 0 < len(name) <= 128 and name.isprintable() and "/" not in name):
            raise TaskConfigError(f"{what}: {name!r} is not a name (1 to 128 printable characters, no '/')")
    if len(set(value)) != len(value):
        raise TaskConfigError(f"{what} names a dimension twice: {value}")
    return tuple(value)


def _number(value, what: str) -> float:
    if type(value) not in (int, float) or not math.isfinite(value):
        raise TaskConfigError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _per_name(value, names: tuple[str, ...], what: str, default: float) -> np.ndarray:
    """A number for every name, or a list with one number per name; ``default`` for None."""
    if value is None:
        return np.full(len(names), default)
    values = [value] * len(names) if not isinstance(value, list) else value
    if len(values) != len(names):
        raise TaskConfigError(f"{what} must be a number or {len(names)} numbers (one per action), got {value!r}")
    return np.array([_number(v, what) for v in values], np.float64)


def _table(value, what: str, keys: set[str]) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TaskConfigError(f"{what} must be a table, got {value!r}")
    unknown = set(value) - keys
    if unknown:
        raise TaskConfigError(f"{what}: unknown key {sorted(unknown)[0]!r}; it takes {', '.join(sorted(keys))}")
    return value


class DeclaredTask(Task):
    """A task declared as data, without an env of its own (a labelled dataset's); see the module
    docstring. Collection and evaluation need a subclass that drives something."""

    name = "declared"
    requires_limits: ClassVar[bool] = False
    """Whether ``action.max_step`` and the workspace ``limits`` must be declared (a robot)."""

    def __init__(self, *, fps: int, max_steps: int, state: dict, action: dict, modes: list, cycle: list | None = None,
                 policy: dict | None = None, limits: dict | None = None, success: list | None = None,
                 title: str | None = None, source: dict | None = None, partial_automation: bool = True):
        self._config = {"fps": fps, "max_steps": max_steps, "state": state, "action": action, "modes": modes,
                        "cycle": cycle, "policy": policy, "limits": limits, "success": success, "title": title,
                        "source": source, "partial_automation": partial_automation}
        for key in ("fps", "max_steps"):
            if type(self._config[key]) is not int:
                raise TaskConfigError(f"{key} must be a whole number, got {self._config[key]!r}")
        if title is not None and not isinstance(title, str):
            raise TaskConfigError(f"title must be text, got {title!r}")
        if source is not None and not isinstance(source, dict):
            raise TaskConfigError(f"source (where the declaration came from) must be a table, got {source!r}")
        if not isinstance(partial_automation, bool):
            raise TaskConfigError(f"partial_automation must be true or false, got {partial_automation!r}")
        state = _table(state, "state", {"robot", "environment"})
        self._robot_state = _names(state.get("robot"), "state.robot")
        self._environment_state = _names(state.get("environment", []), "state.environment", allow_empty=True)
        self._state_names = _names(list(self._robot_state + self._environment_state), "state")
        action = _table(action, "action", {"names", "units", "max_step"})
        self._action_names = _names(action.get("names"), "action.names")
        units = action.get("units", [None] * len(self._action_names))
        if not (isinstance(units, list) and len(units) == len(self._action_names)
                and all(u is None or isinstance(u, str) for u in units)):
            raise TaskConfigError(f"action.units must be one unit per action, got {units!r}")
        self._units = tuple(units)
        self._check_limits(action, _table(limits, "limits", {"low", "high", "disturbance_fraction"}))
        policy = _table(policy, "policy", {"action_inputs", "mode_inputs"})
        self._action_inputs = self._state_subset(policy.get("action_inputs", list(self._state_names)),
                                                 "policy.action_inputs")
        self._mode_inputs = self._state_subset(policy.get("mode_inputs", list(self._state_names)), "policy.mode_inputs")
        self._declared_modes, self._motions = self._parse_modes(modes)
        self._declared_cycle = self._parse_cycle(cycle)
        self._success = self._parse_success(success)

    # Parsing ---------------------------------------------------------------------------

    def _check_limits(self, action: dict, limits: dict) -> None:
        names = self._action_names
        if self.requires_limits:
            for key, table in (("max_step", action), ("low", limits), ("high", limits)):
                if key not in table:
                    raise TaskConfigError(f"{'action' if table is action else 'limits'}.{key} is required: a robot "
                                          f"moves only within declared limits")
        self.max_step = _per_name(action.get("max_step"), names, "action.max_step", math.inf)
        if np.any(self.max_step <= 0):
            raise TaskConfigError("action.max_step must be positive")
        self.low = _per_name(limits.get("low"), names, "limits.low", -math.inf)
        self.high = _per_name(limits.get("high"), names, "limits.high", math.inf)
        if np.any(self.low >= self.high):
            raise TaskConfigError("limits.low must be below limits.high for every action")
        fraction = limits.get("disturbance_fraction")
        if fraction is None:
            self._disturbance_bound = None
        else:
            fraction = _number(fraction, "limits.disturbance_fraction")
            if not (0 <= fraction <= 1 and np.all(np.isfinite(self.high - self.low))):
                raise TaskConfigError("limits.disturbance_fraction must be from 0 to 1, with limits.low and "
                                      "limits.high declared")
            self._disturbance_bound = (fraction * (self.high - self.low)).astype(np.float32)

    def _state_subset(self, value, what: str) -> tuple[str, ...]:
        names = _names(value, what)
        unknown = [n for n in names if n not in self._state_names]
        if unknown:
            raise TaskConfigError(f"{what}: {unknown[0]!r} is not a state name")
        return names

    def index(self, name: str) -> int:
        """Position of the state dimension ``name``."""
        return self._state_names.index(name)

    def _parse_modes(self, modes) -> tuple[tuple[Mode, ...], list]:
        if not isinstance(modes, list) or not 1 <= len(modes) <= MAX_MODES:
            raise TaskConfigError(f"modes must be a list of 1 to {MAX_MODES} tables, got {_shown(modes)}")
        table, motions = [], []
        for i, m in enumerate(modes):
            m = _table(m, f"modes[{i}]", {"name", "manual", "delta", "target"})
            (name,) = _names([m.get("name")], f"modes[{i}].name")
            if not isinstance(m.get("manual"), bool):
                raise TaskConfigError(f"mode {name}: manual must be true or false")
            table.append(Mode(i, name, m["manual"]))
            motions.append(self._parse_motion(name, m))
        if len({m.name for m in table}) != len(table):
            raise TaskConfigError("two modes have the same name")
        if not any(m.manual for m in table):
            raise TaskConfigError("no mode is manual: an operator's demonstrations need at least one")
        return tuple(table), motions

    def _parse_motion(self, mode: str, m: dict):
        kinds = [k for k in ("delta", "target") if k in m]
        if m["manual"]:
            if kinds:
                raise TaskConfigError(f"mode {mode} is manual; only automatic modes declare a {kinds[0]}")
            return None
        if len(kinds) != 1:
            raise TaskConfigError(f"automatic mode {mode} needs exactly one motion: delta or target")
        kind, motion = kinds[0], _table(m[kinds[0]], f"mode {mode}: {kinds[0]}", set(self._action_names))
        if not motion:
            raise TaskConfigError(f"mode {mode}: {kind} moves no action")
        if kind == "delta":
            step = np.zeros(len(self._action_names), np.float32)
            for name, value in motion.items():
                step[self._action_names.index(name)] = _number(value, f"mode {mode}: delta.{name}")
            return ("delta", np.clip(step, -self.max_step, self.max_step).astype(np.float32))
        goals = []
        for name, value in motion.items():
            if name not in self._state_names:
                raise TaskConfigError(f"mode {mode}: target.{name} needs {name!r} among the state names (where it is)")
            goal = value if isinstance(value, str) else _number(value, f"mode {mode}: target.{name}")
            if isinstance(goal, str) and goal not in self._state_names:
                raise TaskConfigError(f"mode {mode}: target.{name} = {goal!r} is not a state name")
            goals.append((self._action_names.index(name), self.index(name),
                          self.index(goal) if isinstance(goal, str) else None, goal))
        return ("target", goals)

    def _parse_cycle(self, cycle) -> tuple[int, ...]:
        if cycle is None:
            return tuple(m.id for m in self._declared_modes)
        names = [m.name for m in self._declared_modes]
        if (not isinstance(cycle, list) or not cycle or any(c not in names for c in cycle)
                or len(set(cycle)) != len(cycle)):
            raise TaskConfigError(f"cycle must name each of some modes ({', '.join(names)}) once, got {cycle!r}")
        return tuple(names.index(c) for c in cycle)

    def _parse_success(self, success) -> list:
        if success is None:
            return []
        if not isinstance(success, list) or len(success) > MAX_VECTOR_WIDTH:
            raise TaskConfigError(f"success must be a list of conditions, got {success!r}")
        rules = []
        for i, c in enumerate(success):
            c = _table(c, f"success[{i}]", {"name", "min", "max", "near", "within"})
            if c.get("name") not in self._state_names:
                raise TaskConfigError(f"success[{i}]: name must be a state name, got {c.get('name')!r}")
            if ("near" in c) != ("within" in c) or not ({"min", "max", "near"} & set(c)):
                raise TaskConfigError(f"success[{i}] needs min and/or max, or near with within")
            if "near" in c and c["near"] not in self._state_names:
                raise TaskConfigError(f"success[{i}]: near must be a state name, got {c['near']!r}")
            bounds = [_number(c[k], f"success[{i}].{k}") if k in c else default
                      for k, default in (("min", -math.inf), ("max", math.inf), ("within", math.inf))]
            rules.append((self.index(c["name"]), bounds[0], bounds[1],
                          self.index(c["near"]) if "near" in c else None, bounds[2]))
        return rules

    # Task ------------------------------------------------------------------------------

    @property
    def config(self) -> dict[str, Any]:
        return {k: v for k, v in self._config.items() if v is not None}

    @property
    def modes(self) -> tuple[Mode, ...]:
        return self._declared_modes if self._config["partial_automation"] else (Mode(0, "manual", True),)

    @property
    def cycle(self) -> tuple[int, ...]:
        return self._declared_cycle if self._config["partial_automation"] else (0,)

    @property
    def state_names(self) -> tuple[str, ...]:
        return self._state_names

    @property
    def robot_state_names(self) -> tuple[str, ...]:
        """The robot's own state (``observation.state``)."""
        return self._robot_state

    @property
    def environment_state_names(self) -> tuple[str, ...]:
        """The scene's state (``observation.environment_state``)."""
        return self._environment_state

    @property
    def action_names(self) -> tuple[str, ...]:
        return self._action_names

    @property
    def action_units(self) -> tuple[str | None, ...]:
        return self._units

    @property
    def action_policy_inputs(self) -> tuple[str, ...]:
        return self._action_inputs

    @property
    def mode_policy_inputs(self) -> tuple[str, ...]:
        return self._mode_inputs

    @property
    def fps(self) -> int:
        return self._config["fps"]

    @property
    def max_steps(self) -> int:
        return self._config["max_steps"]

    @property
    def disturbance_bound(self) -> np.ndarray | None:
        return self._disturbance_bound

    @property
    def robot_type(self) -> str | None:
        """None: a declaration names no robot (a labelled dataset keeps its source's)."""
        return None

    def auto_action(self, mode: int, state: np.ndarray) -> np.ndarray:
        if self.is_manual(mode):
            raise ValueError(f"mode {mode} ({self.modes[mode].name}) is manual")
        kind, motion = self._motions[mode]
        if kind == "delta":
            return motion.copy()
        action = np.zeros(len(self._action_names), np.float64)
        for a, now, goal_index, goal in motion:
            action[a] = (state[goal_index] if goal_index is not None else goal) - state[now]
        return np.clip(action, -self.max_step, self.max_step).astype(np.float32)

    def succeeded(self, state: np.ndarray) -> bool:
        """Whether every success condition holds at ``state`` (False without conditions)."""
        if not self._success:
            return False
        for i, low, high, near, within in self._success:
            value = float(state[i])
            if not low <= value <= high or (near is not None and abs(value - float(state[near])) > within):
                return False
        return True

    def make_env(self, render_mode: str | None = None):
        source = self._config["source"] or {}
        dataset, rules = source.get("dataset", "SOURCE"), source.get("rules", "FILE")
        raise TaskConfigError(f"a declared task has no env to run; to collect and evaluate, label the data for a "
                              f"robot's task file: `dipa dataset label-modes {shlex.quote(str(dataset))} --rules "
                              f"{shlex.quote(str(rules))} --task-file TASK_FILE --out DIR` (see docs/robots.md)")
