"""The learned DIPA system as a LeRobot policy, type ``dipa`` (``--policy.path=DIR``): a
configuration and a policy class as LeRobot's own policies are laid out (``configuration_dipa``,
``modeling_dipa``, ``processor_dipa``), registered when the ``lerobot_policy_dipa`` plugin
distribution imports ``configuration_dipa``; ``export`` writes such a folder from a trained set."""
