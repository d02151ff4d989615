"""Robots dipa ships for LeRobot's Robot API (registered by the ``lerobot_robot_dipa_sim``
plugin distribution): ``dipa_sim_arm``, a simulated arm that needs no hardware."""
