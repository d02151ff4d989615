"""A LeRobot teleoperator plugin (``lerobot_teleoperator_*``): a leader that a person moves
toward the follower's target at a steady pace, pressing ``button`` once the follower is over
it and ``stop`` after ``stop_after`` reads (0: never)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lerobot.teleoperators import Teleoperator, TeleoperatorConfig

from lerobot_robot_dipa_point import HOME_Z, ROBOTS


@TeleoperatorConfig.register_subclass("dipa_leader")
@dataclass(kw_only=True)
class DipaLeaderConfig(TeleoperatorConfig):
    follow: str
    speed: float = 1.0
    stop_after: int = 0


class DipaLeader(Teleoperator):
    config_class = DipaLeaderConfig
    name = "dipa_leader"

    def __init__(self, config: DipaLeaderConfig):
        super().__init__(config)
        self.config = config
        self.connected = False
        self.reads = 0

    @property
    def action_features(self) -> dict:
        return {"x.pos": float, "y.pos": float, "z.pos": float, "button": bool, "stop": bool}

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self.connected

    def connect(self, calibrate: bool = True) -> None:
        self.connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_action(self) -> dict:
        assert self.connected
        self.reads += 1
        robot = ROBOTS[self.config.follow]
        here, target = robot.position, robot.target
        step = np.clip(target - here[:2], -self.config.speed, self.config.speed)
        over = bool(np.all(np.abs(target - here[:2]) < 0.5) and here[2] > HOME_Z - 1)
        return {"x.pos": here[0] + step[0], "y.pos": here[1] + step[1], "z.pos": here[2], "button": over,
                "stop": bool(self.config.stop_after and self.reads >= self.config.stop_after)}

    def send_feedback(self, feedback: dict) -> None:
        pass

    def disconnect(self) -> None:
        self.connected = False
