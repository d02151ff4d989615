"""Find operators by name through the ``dipa.operators`` entry-point group, and the scripted
operator's controller of a task through ``dipa.controllers`` (keyed by task name), loading lazily.

A plugin package is a full citizen by registering in the same groups as dipa's own backends:

    [project.entry-points."dipa.tasks"]        my_task = "my_pkg.task:MyTask"
    [project.entry-points."dipa.controllers"]  my_task = "my_pkg.controller:MyController"
    [project.entry-points."dipa.operators"]    my-operator = "my_pkg.operator:MyOperator"
"""

from __future__ import annotations

import functools
import inspect
from importlib.metadata import entry_points
from typing import Any

from dipa_cli.dataset.episode import OPERATOR_KIND
from dipa_cli.errors import DipaError

GROUP = "dipa.operators"
CONTROLLER_GROUP = "dipa.controllers"


class OperatorConfigError(DipaError, ValueError):
    """No operator of that name, an option it does not take, or a task it cannot operate."""


@functools.cache
def _group(group: str) -> dict:
    """Read once per process, as the tasks' (``tasks.registry._entry_points``)."""
    return {ep.name: ep for ep in entry_points(group=group)}


def _entry_points() -> dict:
    return _group(GROUP)


def available_operators() -> list[str]:
    """Names of the installed operators, sorted."""
    return sorted(_entry_points())


def operator_class(name: str) -> type:
    """The class of the operator ``name``, not constructed."""
    found = _entry_points()
    if name not in found:
        raise OperatorConfigError(f"unknown operator {name!r}; "
                                  f"available: {', '.join(sorted(found)) or 'none'}")
    return found[name].load()


def load_operator(name: str, task, **options: Any):
    """The operator ``name`` for ``task``, constructed with ``options``."""
    cls = operator_class(name)
    if not (isinstance(getattr(cls, "kind", None), str) and OPERATOR_KIND.fullmatch(cls.kind)):
        raise OperatorConfigError(f"operator {name!r} has kind {getattr(cls, 'kind', None)!r}; a kind is a plain "
                                  f"name ({OPERATOR_KIND.pattern})")
    try:
        inspect.signature(cls).bind(task, **options)
    except TypeError as err:
        accepted = ", ".join(list(inspect.signature(cls).parameters)[1:])
        raise OperatorConfigError(f"operator {name!r}: {err}; its options are {accepted}") from None
    return cls(task, **options)


def controller_class(task_name: str) -> type:
    """The scripted controller registered for the task ``task_name`` (``dipa.controllers``)."""
    found = _group(CONTROLLER_GROUP)
    if task_name not in found:
        raise OperatorConfigError(f"no scripted operator for task {task_name!r}; "
                                  f"controllers are installed for {', '.join(sorted(found)) or 'no task'}")
    return found[task_name].load()
