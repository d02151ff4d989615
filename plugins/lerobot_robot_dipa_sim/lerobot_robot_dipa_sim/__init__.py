"""Registers LeRobot's robot type ``dipa_sim_arm`` (see ``dipa_cli.robots.sim_arm``)."""

from dipa_cli.robots.config_sim_arm import SimArmConfig

__all__ = ["SimArmConfig"]
