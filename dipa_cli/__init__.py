"""dipa: robust imitation learning under partial automation (DIPA) over LeRobot datasets."""
