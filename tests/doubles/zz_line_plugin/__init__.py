"""A third-party dipa plugin, as a package outside dipa would be: a task, the scripted
controller of that task, and operators, registered only through entry points (the tests
write its dist-info). Nothing in dipa names any of them.

The task: a point on a line walks by hand to a goal drawn at reset (mode ``walk``), then an
automatic push (mode ``push``) carries it two units beyond, which ends the episode.
"""

from __future__ import annotations

import gymnasium
import numpy as np

from dipa_cli.operators.base import Operator
from dipa_cli.operators.scripted import Controller
from dipa_cli.tasks.base import Mode, Task

PUSH = 0.5
BEYOND = 2.0


class LineTask(Task):
    name = "zz_line"
    judge = "zz-stubborn"

    def __init__(self, partial_automation: bool = True, max_steps: int = 40):
        self._partial_automation, self._max_steps = partial_automation, max_steps

    @property
    def config(self):
        return {"partial_automation": self._partial_automation, "max_steps": self._max_steps}

    @property
    def modes(self):
        if not self._partial_automation:
            return (Mode(0, "manual", True),)
        return (Mode(0, "walk", True), Mode(1, "push", False))

    @property
    def cycle(self):
        return tuple(m.id for m in self.modes)

    state_names = ("x", "goal")
    action_names = ("dx",)
    action_policy_inputs = ("x", "goal")
    fps = 10

    @property
    def max_steps(self):
        return self._max_steps

    def auto_action(self, mode, state):
        return np.array([PUSH], np.float32)

    def make_env(self, render_mode=None):
        return LineEnv()


class LineEnv(gymnasium.Env):
    def __init__(self):
        self.observation_space = gymnasium.spaces.Box(-20, 20, (2,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._state = np.array([0.0, self.np_random.uniform(3, 8)], np.float32)
        return self._state.copy(), {}

    def step(self, action):
        self._state[0] += float(np.clip(action[0], -1, 1))
        return self._state.copy(), 0.0, bool(self._state[0] >= self._state[1] + BEYOND), False, {}


class LineController(Controller):
    """Walks to the goal; the walk is over within 0.3 of it."""

    def __init__(self, task):
        self.task, self.segment = task, None

    def start(self, segment):
        self.segment = segment

    def finished(self, segment, state):
        return segment == 0 and abs(float(state[1] - state[0])) < 0.3

    def manual_action(self, segment, state):
        return np.clip(0.8 * (state[1:2] - state[0:1]), -1, 1).astype(np.float32)

    def derive_memory(self, segment, state):
        self.start(segment)
        return True


class StubbornOperator(Operator):
    """Never switches: as the task's judge, it calls every learned switch wrong."""

    kind = "zz-stubborn"

    def next_mode(self, state, mode):
        return mode

    def act(self, state, mode):
        return np.zeros(1, np.float32)


class SteadyOperator(Operator):
    """Walks at full speed and switches one step past the goal; answers the Σ update's query."""

    kind = "zz-steady"

    def next_mode(self, state, mode):
        if mode == 0 and self.task.partial_automation and state[0] >= state[1]:
            return self.task.next_mode(mode)
        return mode

    def act(self, state, mode):
        return self.manual_action(state, mode)

    def manual_action(self, state, mode):
        return np.array([1.0 if state[0] < state[1] else -1.0], np.float32)


class ShoutingOperator(SteadyOperator):
    """A kind that is not a plain name: dipa refuses to load it."""

    kind = "STEADY!"
