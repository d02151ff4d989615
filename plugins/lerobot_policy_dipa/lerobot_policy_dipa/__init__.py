"""Registers the LeRobot policy type ``dipa`` (see ``dipa_cli.learning.lerobot_dipa``)."""

from dipa_cli.learning.lerobot_dipa.configuration_dipa import DipaConfig

__all__ = ["DipaConfig"]
