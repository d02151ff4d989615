"""The configuration of ``dipa_sim_arm`` (``--robot.type=dipa_sim_arm``); the robot is ``sim_arm.SimArm``."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots import RobotConfig


@RobotConfig.register_subclass("dipa_sim_arm")
@dataclass(kw_only=True)
class SimArmConfig(RobotConfig):
    action_space: str = "position"
    """What the arm declares it takes: ``position``, targets ``x.pos``, ``y.pos``, ``z.pos`` in cm
    (dipa's tasks, lerobot-rollout), or ``ee_delta``, ``delta_x``, ``delta_y``, ``delta_z``, as
    LeRobot's end-effector robots do (``lerobot-record`` with ``--teleop.type=keyboard_ee``). It
    moves for either."""
    ee_step: float = 1.0
    """cm per step of a ``delta_*`` of 1."""
    step_s: float = 0.1
    """Simulated seconds per ``send_action``."""
    home: tuple[float, float, float] = (0.0, 0.0, 8.0)
    """Where the tool is at ``connect`` (cm)."""
    button: tuple[float, float] = (5.0, 3.0)
    """Where the button is on the table (cm)."""
    camera: bool = False
    """Observe the overview camera as ``overview`` (camera_height × camera_width × 3)."""
    camera_width: int = 64
    camera_height: int = 48

    def __post_init__(self):
        super().__post_init__()
        if self.action_space not in ("position", "ee_delta"):
            raise ValueError(f"action_space must be position or ee_delta, got {self.action_space!r}")
        if not (0 < self.step_s <= 1 and 0 < self.ee_step <= 10):
            raise ValueError("step_s must be in (0, 1] and ee_step in (0, 10]")
        if not (0 < self.camera_width <= 640 and 0 < self.camera_height <= 480):
            raise ValueError("camera frames are at most 640×480")
