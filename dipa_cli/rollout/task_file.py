"""Task files: a task's options written down in TOML, the backend named by ``task``.

    task = "lerobot_robot"
    fps = 10
    ...

The file may come from anywhere: it is read through ``dataset.paths`` (a regular file, no
link, at most ``limits.MAX_TASK_FILE_BYTES``) and parsed with the standard library's tomllib;
what the options mean is the task's to check.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from dipa_cli import limits
from dipa_cli.dataset import paths
from dipa_cli.errors import DipaError


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """The TOML table in the file ``path``, each failure as one line."""
    data = paths.read_file(Path(path), limits.MAX_TASK_FILE_BYTES, missing=f"{what} {path} does not exist")
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as err:
        raise DipaError(f"{what} {path} is not valid TOML: {str(err).splitlines()[0][:160]}") from None


def read_task_file(path: Path) -> tuple[str, dict[str, Any]]:
    """The task a task file names and the options it gives that task."""
    options = read_toml(path, "task file")
    name = options.pop("task", None)
    if not isinstance(name, str):
        raise DipaError(f"task file {path} must name its task backend, e.g. task = \"lerobot_robot\" (see `dipa tasks`)")
    return name, options
