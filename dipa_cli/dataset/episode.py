"""One recorded episode as numpy arrays, the unit every dipa command reads and writes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Episode:
    """Per-step arrays of one episode plus its provenance.

    ``action`` is the operator's clean action (the training label); the executed action was
    ``action + disturbance``; ``disturbance`` is zero on automatic steps.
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

    def __post_init__(self):
        self.state = np.asarray(self.state, np.float32)
        self.action = np.asarray(self.action, np.float32)
        self.disturbance = np.asarray(self.disturbance, np.float32)
        self.mode = np.asarray(self.mode, np.int64).reshape(-1)

    def __len__(self) -> int:
        return len(self.mode)

    @property
    def executed_action(self) -> np.ndarray:
        return self.action + self.disturbance

    def manual_steps(self, manual_modes) -> int:
        return int(np.isin(self.mode, list(manual_modes)).sum())

    @property
    def mode_switches(self) -> int:
        return int(np.count_nonzero(np.diff(self.mode)))
