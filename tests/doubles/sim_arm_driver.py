"""A scripted operator of the simulated arm's task file (plugins/lerobot_robot_dipa_sim/sim_arm.toml):
it moves over the button at (5, 3) at full speed and switches to the automatic press there."""

import numpy as np

from dipa_cli.operators.base import Operator

BUTTON = np.array([5.0, 3.0])


class SimArmDriver(Operator):
    kind = "zz-sim-driver"

    def next_mode(self, state, mode):
        over = np.all(np.abs(state[:2] - BUTTON) < 0.3)
        return self.task.next_mode(mode) if mode == 0 and over else mode

    def act(self, state, mode):
        return self.manual_action(state, mode)

    def manual_action(self, state, mode):
        return np.array([*np.clip(BUTTON - state[:2], -1.0, 1.0), 0.0], np.float32)
