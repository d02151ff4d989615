"""Find operators by name through the ``dipa.operators`` entry-point group, loading lazily."""

from __future__ import annotations

import inspect
from importlib.metadata import entry_points
from typing import Any

from dipa_cli.errors import DipaError

GROUP = "dipa.operators"


class OperatorConfigError(DipaError, ValueError):
    """No operator of that name, an option it does not take, or a task it cannot operate."""


def _entry_points() -> dict:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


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
    try:
        inspect.signature(cls).bind(task, **options)
    except TypeError as err:
        accepted = ", ".join(list(inspect.signature(cls).parameters)[1:])
        raise OperatorConfigError(f"operator {name!r}: {err}; its options are {accepted}") from None
    return cls(task, **options)
