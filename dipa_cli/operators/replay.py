"""Replay a recording: the mode decisions and clean actions of a dataset's episodes, open loop.

    dipa collect --task reach --iter 2 --operator replay --operator-option dataset=datasets/reach-dipa \\
        --operator-option episode=0 --dataset datasets/reach-rerecorded

The j-th episode of a collection replays episode ``episode + j`` of ``dataset``, step by step,
whatever the state; the collection adds Σ_k's disturbance as usual. With the same env seed
(same ``--seed``, iteration and episode number as the recording) an undisturbed replay
reproduces the recording exactly. When the recording ends before the env does (another seed,
a disturbance), the episode ends there; the collection stops when no recorded episode is left.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dipa_cli.dataset import DipaDataset
from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import OperatorConfigError


class ReplayOperator(Operator):
    """Replays episodes ``episode``, ``episode + 1``, ... of the dataset at ``dataset``."""

    kind = "replay"

    def __init__(self, task, *, dataset: str | Path, episode: int = 0, operator_id: str | None = None):
        ds = DipaDataset.open(dataset)
        if ds.task_name != task.name or ds.modes != [m.to_dict() for m in task.modes] \
                or ds.action_names != list(task.action_names):
            raise OperatorConfigError(f"replay: {dataset} holds task {ds.task_name} with modes "
                                      f"{[m['name'] for m in ds.modes]}, not {task.name} with modes "
                                      f"{[m.name for m in task.modes]}")
        self._recorded = {ep.index: ep for ep in ds.iter_episodes()}
        if int(episode) not in self._recorded:
            raise OperatorConfigError(f"replay: {dataset} has episodes 0..{ds.num_episodes - 1}, not {episode}")
        super().__init__(task, operator_id=operator_id or f"replay:{Path(dataset).name}")
        self._next = int(episode)
        self._episode = None
        self._t = 0

    def reset(self, state: np.ndarray, *, rng: np.random.Generator) -> None:
        self._episode, self._t = self._recorded[self._next], 0
        self._next += 1

    def next_mode(self, state: np.ndarray, mode: int) -> int:
        self._t += 1
        return int(self._episode.mode[self._t - 1])

    def act(self, state: np.ndarray, mode: int) -> np.ndarray:
        return self._episode.action[self._t - 1].copy()

    def done(self) -> bool:
        return self._t >= len(self._episode)

    def stopped(self) -> bool:
        return self._next not in self._recorded
