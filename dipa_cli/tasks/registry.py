"""Find tasks by name through the ``dipa.tasks`` entry-point group, loading only the one asked for."""

from __future__ import annotations

import functools
import inspect
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any

from dipa_cli.limits import MAX_EPISODE_FRAMES, MAX_FPS
from dipa_cli.tasks.base import Task, TaskConfigError

GROUP = "dipa.tasks"


@functools.cache
def _entry_points() -> dict:
    """Read once per process: ``entry_points`` scans every installed distribution (tens of ms
    in an environment with lerobot), and a study builds tasks thousands of times."""
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def available_tasks() -> list[str]:
    """Names of the installed tasks, sorted."""
    return sorted(_entry_points())


def task_class(name: str) -> type[Task]:
    """The class of the installed task ``name``; ``TaskConfigError`` if there is none."""
    found = _entry_points()
    if name not in found:
        raise TaskConfigError(f"unknown task {name!r}; available: {', '.join(sorted(found)) or 'none'}")
    return found[name].load()


def load_task(name: str, **options: Any) -> Task:
    """The task ``name`` configured with ``options``; ``TaskConfigError`` if either is wrong."""
    task_class_ = task_class(name)
    try:
        inspect.signature(task_class_).bind(**options)
    except TypeError as err:
        accepted = ", ".join(inspect.signature(task_class_).parameters)
        raise TaskConfigError(f"task {name!r}: {err}; its options are {accepted}") from None
    try:
        task = task_class_(**options)
    except TaskConfigError as err:
        raise TaskConfigError(f"task {name!r}: {err}") from None
    if not 1 <= task.max_steps <= MAX_EPISODE_FRAMES:
        raise TaskConfigError(f"task {name!r}: max_steps must be from 1 to {MAX_EPISODE_FRAMES}, got {task.max_steps}")
    if not 1 <= task.fps <= MAX_FPS:
        raise TaskConfigError(f"task {name!r}: fps must be from 1 to {MAX_FPS}, got {task.fps}")
    return task


def stored_config(name: str, config: dict[str, Any]) -> dict[str, Any]:
    """A stored ``Task.config`` as the installed task reads it: the options it leaves out filled in
    with the values it was recorded with (``Task.implied_options``). Unchanged for a task not
    installed here or a config that is not a mapping (the readers' checks refuse those)."""
    if name not in _entry_points() or not isinstance(config, dict):
        return config
    implied = task_class(name).implied_options(config)
    return {**config, **implied} if implied else config


def task_from_config(name: str, config: Mapping[str, Any]) -> Task:
    """Rebuild a task from its name and a stored ``Task.config``."""
    if not isinstance(config, Mapping):
        raise TaskConfigError(f"task {name!r}: config must be a mapping, got {type(config).__name__}")
    return load_task(name, **stored_config(name, dict(config)))
