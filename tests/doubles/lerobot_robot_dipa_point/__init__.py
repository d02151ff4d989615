"""A LeRobot robot plugin as a third party would write one (``lerobot_robot_*``, its config
class registered with ``RobotConfig.register_subclass``): a point that goes where it is sent,
within reach of a target drawn at connection. Once the point has come down on the target and
risen again, a new target is drawn (a person resetting the scene after a success).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lerobot.robots import Robot, RobotConfig

ROBOTS: dict[str, "DipaPoint"] = {}
"""Every robot made, by id: the leader double follows one of them."""

HOME_Z = 5.0


@RobotConfig.register_subclass("dipa_point")
@dataclass(kw_only=True)
class DipaPointConfig(RobotConfig):
    seed: int = 0
    reach: float = 8.0


class DipaPoint(Robot):
    config_class = DipaPointConfig
    name = "dipa_point"

    def __init__(self, config: DipaPointConfig):
        super().__init__(config)
        self.config = config
        self.connected = False
        self.sent: list[dict] = []
        ROBOTS[config.id] = self

    @property
    def observation_features(self) -> dict:
        return {"x.pos": float, "y.pos": float, "z.pos": float, "target.x": float, "target.y": float}

    @property
    def action_features(self) -> dict:
        return {"x.pos": float, "y.pos": float, "z.pos": float}

    @property
    def is_connected(self) -> bool:
        return self.connected

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True
        self.rng = np.random.default_rng(self.config.seed)
        self.position = np.array([0.0, 0.0, HOME_Z])
        self.target = self.rng.uniform(-self.config.reach, self.config.reach, 2)
        self.pressed = False

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict:
        assert self.connected
        x, y, z = self.position
        return {"x.pos": x, "y.pos": y, "z.pos": z, "target.x": self.target[0], "target.y": self.target[1]}

    def send_action(self, action: dict) -> dict:
        assert self.connected
        self.sent.append(dict(action))
        self.position = np.array([action["x.pos"], action["y.pos"], action["z.pos"]], np.float64)
        if self.position[2] <= 0.5 and np.all(np.abs(self.position[:2] - self.target) <= 1.0):
            self.pressed = True
        elif self.pressed and self.position[2] >= HOME_Z - 0.1:
            self.target, self.pressed = self.rng.uniform(-self.config.reach, self.config.reach, 2), False
        return action

    def disconnect(self) -> None:
        self.connected = False
