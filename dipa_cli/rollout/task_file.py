"""Task files: a task's options written down in TOML, the backend named by ``task``.

    task = "lerobot_robot"
    fps = 10
    ...

The file may come from anywhere: it is read with ``dataset.paths.read_toml`` (a regular file,
no link, at most ``limits.MAX_TASK_FILE_BYTES``); what the options mean is the task's to check.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dipa_cli.dataset import paths
from dipa_cli.errors import DipaError


def read_task_file(path: Path) -> tuple[str, dict[str, Any]]:
    """The task a task file names and the options it gives that task."""
    options = paths.read_toml(path, "task file")
    name = options.pop("task", None)
    if not isinstance(name, str):
        raise DipaError(f"task file {path} must name its task backend, "
                        "e.g. task = \"lerobot_robot\" (see `dipa tasks`)")
    return name, options
