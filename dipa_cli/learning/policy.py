"""``Policy``: what a rollout asks of a learned system (``LearnedSystem``, ``LeRobotPolicy``).

A class that subclasses ``Policy`` takes its defaults (episodes one at a time, nothing to reset
or watch); one that only has the methods a rollout calls fits it too, as a protocol does.
"""

from __future__ import annotations

from typing import ClassVar, Protocol

import numpy as np


class Policy(Protocol):
    seed: int
    """The training seed, as the evaluation's results name the system."""

    lockstep: ClassVar[bool] = False
    """Whether ``decide_modes_each`` and ``manual_actions_each`` answer each row of a batch as
    they would the row alone, so that test episodes may be stepped together; False: one
    episode at a time (a policy that remembers its earlier steps and watches one env)."""

    def decide_mode(self, state: np.ndarray, current_mode: int, constrained: bool = True) -> int:
        """The mode for this step from ``current_mode`` (constrained: stay or advance in the
        task's cycle)."""
        ...

    def manual_action(self, state: np.ndarray, mode: int) -> np.ndarray:
        """The action of manual ``mode`` in ``state``."""
        ...

    def decide_modes_each(self, states: np.ndarray, current_modes: np.ndarray,
                          constrained: bool = True) -> np.ndarray:
        """``decide_mode`` for each row (asked only of a ``lockstep`` policy)."""
        raise NotImplementedError

    def manual_actions_each(self, states: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """``manual_action`` for each row (asked only of a ``lockstep`` policy)."""
        raise NotImplementedError

    def reset(self, seed: int) -> None:
        """A test episode from env seed ``seed`` starts."""

    def watch(self, env) -> None:
        """The env whose episodes it will act in (a policy that sees camera views of it)."""
