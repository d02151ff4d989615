"""The configuration of the ``dipa`` LeRobot policy: the trained system's ``system.json`` and
the task it runs, with how LeRobot's observation and action vectors name their dimensions."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.policies import PreTrainedConfig


@PreTrainedConfig.register_subclass("dipa")
@dataclass
class DipaConfig(PreTrainedConfig):
    system: dict[str, Any] = field(default_factory=dict)
    """The trained system's ``system.json``: networks, their inputs and normalisation, modes, cycle."""
    task_name: str = ""
    task_config: dict[str, Any] = field(default_factory=dict)
    """The task the system was trained on (``Task.config``): its automatic motions and limits."""
    state_layout: dict[str, list[str]] = field(default_factory=dict)
    """Observation key (``observation.state``, ``observation.environment_state``) → the state
    names of its dimensions; together they hold every state name."""
    action_feature_names: list[str] | None = None
    """The names of the action vector's dimensions: the task's actions (a dipa env), or every
    action feature of a LeRobot robot (its targets; ``robot_targets``)."""
    robot_targets: bool = False
    """True: the action is the robot's absolute targets (where it is plus the dipa action, each
    change clipped to the task's ``max_step`` and the target to its limits, as dipa's robot env
    sends them; features the task does not move are held where they are); false: the dipa action."""
    constrained: bool = True
    """The mode cycle binds the mode policy (stay or advance), as in ``dipa evaluate``."""

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise NotImplementedError("a dipa policy is trained by `dipa train`, then exported with `dipa export-policy`")

    def get_scheduler_preset(self):
        return None

    def validate_features(self) -> None:
        unknown = sorted(set(self.input_features or {}) - set(self.state_layout))
        if unknown:
            raise ValueError(f"dipa policy: input {unknown[0]!r} has no state layout")
