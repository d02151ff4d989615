"""Operators: whoever gives manual actions and switches modes; discovery by entry points."""

from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import OperatorConfigError, available_operators, load_operator

__all__ = ["Operator", "OperatorConfigError", "available_operators", "load_operator"]
