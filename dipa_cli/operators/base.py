"""The operator interface: whoever gives manual actions and switches modes.

Scripted controllers, a person at a keyboard and a replay of a recording are all operators;
the collection loop sees only this interface.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import numpy as np


class Operator(abc.ABC):
    """Gives the clean manual action and decides the mode, one control step at a time.

    ``kind`` is ``"scripted"``, ``"human"``, ``"replay"`` or a plugin's own plain name (see
    ``registry``); ``id`` names the individual
    operator (a controller version, a person, a recording).
    """

    kind: ClassVar[str]
    commits_each_episode: ClassVar[bool] = False
    """True for an operator whose episodes cost a person's time (a person, a real robot):
    collection commits each episode as it ends instead of every few seconds."""

    def __init__(self, task, *, operator_id: str | None = None):
        self.task = task
        self.id = operator_id or f"{self.kind}-{task.name}"

    def attach(self, env, *, iteration: int, sigma: np.ndarray) -> None:
        """Called once before a collection with its env, the iteration k and Σ_k; an operator
        that shows the scene to a person opens its window here."""

    def close(self) -> None:
        """Called once when the collection ends, however it ends."""

    def reset(self, state: np.ndarray, *, rng: np.random.Generator) -> None:
        """Called once at the start of each episode with the initial state."""

    @abc.abstractmethod
    def next_mode(self, state: np.ndarray, mode: int) -> int:
        """The mode for this step given the state and the previous step's mode: either
        ``mode`` (stay) or ``task.next_mode(mode)`` (advance). Called before ``act``."""

    @abc.abstractmethod
    def act(self, state: np.ndarray, mode: int) -> np.ndarray:
        """The operator's clean action in a manual ``mode`` (float32, shape (A,))."""

    def manual_action(self, state: np.ndarray, mode: int) -> np.ndarray | None:
        """What this operator would do by hand in manual ``mode`` at ``state`` (float32, (A,)),
        or None when it cannot say.

        The Σ update of DIPA asks this at steps where the learned mode policy predicts a manual
        mode the operator was not in. The answer must be a pure function of ``(state, mode)``:
        no memory of earlier calls, of ``act`` or of the episode, and no side effects. A person,
        a replay and imported data cannot answer (None, this default)."""
        return None

    def executed(self, disturbance: np.ndarray) -> None:
        """Called after each manual step with the disturbance ε added to its clean action
        (an operator showing the scene to a person shows it)."""

    def done(self) -> bool:
        """True when the operator wants to end the current episode now (checked after every step)."""
        return False

    def discarded(self) -> bool:
        """True when the episode that just ended is to be thrown away and run again (a person's
        botched demonstration); checked after each episode, before it is recorded."""
        return False

    def stopped(self) -> bool:
        """True when the operator wants no more episodes (a person closing the window, a replay
        out of recordings); checked after each episode."""
        return False
