"""One recorded episode as numpy arrays, the unit every dipa command reads and writes."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

OPERATOR_KIND = re.compile(r"[a-z][a-z0-9_-]{0,63}")
"""What an operator kind looks like (the dataset schema's ``operator.kind`` pattern): any plain
name, so that a plugin's operators are recorded as themselves."""
IMPORTED = "imported"
"""The operator kind of episodes imported from a recording or dataset that does not say who recorded them."""


@dataclass
class Episode:
    """Per-step arrays of one episode plus its provenance.

    ``action`` is the clean action that ran (the operator's, the training label, unless a
    learned system drove); the executed action was ``action + disturbance``; ``disturbance`` is
    zero on automatic steps.

    A takeover episode (``rollout.takeover``) also has, per step, ``intervention`` (True where
    the operator acted, False where the learned system did) and the operator's intended
    ``operator_mode`` and ``operator_action`` (what it would have done there, whoever acted);
    on intervention steps they equal ``mode`` and ``action``. Every other episode has None:
    the operator acted on every step.
    """

    state: np.ndarray          # (T, S) float32
    action: np.ndarray         # (T, A) float32
    disturbance: np.ndarray    # (T, A) float32
    mode: np.ndarray           # (T,) int64
    iteration: int
    operator_kind: str = "scripted"
    operator_id: str = "scripted"
    seed: int | None = None
    success: bool = False
    duration_s: float | None = None
    """Wall time the operator spent on the episode (the demonstration burden), if measured."""
    images: dict[str, np.ndarray] = field(default_factory=dict)
    """Camera frames to record, feature key (``observation.images.<camera>``) → (T, H, W, 3) uint8."""
    videos: dict[str, Any] = field(default_factory=dict)
    """Camera streams already encoded, feature key → ``video.VideoSegment`` (set when read back)."""
    index: int | None = None
    """Episode index in its dataset; set when read back."""
    extra: dict[str, Any] = field(default_factory=dict)
    intervention: np.ndarray | None = None  # (T,) bool
    operator_mode: np.ndarray | None = None  # (T,) int64
    operator_action: np.ndarray | None = None  # (T, A) float32
    takeover: dict[str, Any] | None = None
    """How a takeover episode was gated (margin, hand-back steps, the learned system that drove)."""

    def __post_init__(self):
        self.state = np.asarray(self.state, np.float32)
        self.action = np.asarray(self.action, np.float32)
        self.disturbance = np.asarray(self.disturbance, np.float32)
        self.mode = np.asarray(self.mode, np.int64).reshape(-1)
        if self.intervention is not None:
            self.intervention = np.asarray(self.intervention, bool).reshape(-1)
            self.operator_mode = np.asarray(self.operator_mode, np.int64).reshape(-1)
            self.operator_action = np.asarray(self.operator_action, np.float32)

    def __len__(self) -> int:
        return len(self.mode)

    @property
    def executed_action(self) -> np.ndarray:
        return self.action + self.disturbance

    def manual_steps(self, manual_modes) -> int:
        return int(np.isin(self.mode, list(manual_modes)).sum())

    @property
    def operator_steps(self) -> np.ndarray:
        """(T,) bool: the steps the operator acted on (all of them but in a takeover episode)."""
        return np.ones(len(self), bool) if self.intervention is None else self.intervention

    def operator_labels(self) -> tuple[np.ndarray, np.ndarray]:
        """(mode, action): what the operator chose at each step — its intended mode and action
        in a takeover episode, the recorded ones otherwise."""
        if self.intervention is None:
            return self.mode, self.action
        return self.operator_mode, self.operator_action

    @property
    def mode_switches(self) -> int:
        return int(np.count_nonzero(np.diff(self.mode)))
