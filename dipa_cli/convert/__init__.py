"""Conversions between a dipa dataset and other forms, outside the dataset core: MCAP export
(``mcap_export``) and import (``mcap_import``), a plain LeRobot dataset brought in
(``import_lerobot``), modes labelled by rules (``labelling``), a dataset edited by LeRobot's
tools adopted again (``adopt``), an older format upgraded (``upgrade``) and datasets merged
(``merge``). Each reads through ``dataset`` (its rules included) and writes a dataset through it."""
