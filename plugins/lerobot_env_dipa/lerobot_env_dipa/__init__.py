"""Registers dipa's tasks as LeRobot's env type ``dipa`` (see ``dipa_cli.lerobot_env``)."""

from dipa_cli.lerobot_env import DipaEnv

__all__ = ["DipaEnv"]
