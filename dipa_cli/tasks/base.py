"""What every dipa task declares: its modes, cycle, state/action layout and automatic actions.

A task class is pure description plus an env factory; it imports nothing else of dipa, and
mujoco only inside ``make_env``. The collection and evaluation loops, the learning code and
the Σ estimate all work from a ``Task`` alone.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np


@dataclass(frozen=True)
class Mode:
    id: int
    name: str
    manual: bool

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "manual": self.manual}


class TaskConfigError(ValueError):
    """A task option has a value the task does not accept."""


@dataclass(frozen=True)
class TaskFlag:
    """A task option that the commands taking task options (collect, evaluate, run) offer under
    a flag of its own, beside ``--option KEY=VALUE`` (``--objects`` for ``n_objects``)."""

    flag: str
    """The flag, e.g. ``--objects``."""
    option: str
    """The task's keyword option it sets, e.g. ``n_objects``."""
    help: str
    repeated_help: str
    """Its help in ``dipa run``, where it is repeated for several values."""
    choices: tuple[str, ...] = ()
    """The values it takes; empty: a whole number in ``int_range``."""
    int_range: tuple[int, int] | None = None
    dataset_suffix: str = "-{}"
    """How its value names the default dataset folder (``-n{}``: ``datasets/pick_place-dipa-n2``)."""


class Task(abc.ABC):
    """One configured task variant (for example pick-and-place, N = 2, threshold X_M, with PA).

    Subclasses set ``name`` and implement the abstract members. ``config`` must be a
    JSON-serialisable dict from which ``type(task)(**config)`` rebuilds an identical task.
    """

    name: ClassVar[str]
    options_added_later: ClassVar[dict[str, Any]] = {}
    """Options the task gained after datasets were first recorded, each with the value those
    older datasets were recorded with (a config that lacks the option meant this value);
    ``dipa dataset upgrade`` writes them into such datasets' configuration."""
    judge: ClassVar[str | None] = None
    """The operator (a name in the ``dipa.operators`` group) whose mode choice in every visited
    state judges the learned system's switches in evaluation; its ``next_mode`` must depend on
    ``(state, mode)`` alone. None: switches are not judged."""
    single_env: ClassVar[bool] = False
    """True when at most one env may exist at a time (it drives a physical machine): evaluation
    then runs in one process."""
    cameras: ClassVar[tuple[str, ...]] = ()
    """Views its env can record as camera streams (``env.unwrapped.render_cameras``)."""
    flags: ClassVar[tuple[TaskFlag, ...]] = ()
    """Its options that the commands offer as flags of their own (``TaskFlag``)."""
    variant_options: ClassVar[tuple[str, ...]] = ()
    """The options whose values make a study's runs different cells of its report."""

    @classmethod
    def variant_title(cls, variant: dict[str, Any]) -> str:
        """How the report names a cell: ``variant`` holds ``variant_options``' values (None: unset)."""
        return ", ".join(f"{key} = {value}" for key, value in variant.items() if value is not None) or "all runs"

    @classmethod
    def implied_options(cls, config: dict[str, Any]) -> dict[str, Any]:
        """The options a stored ``config`` leaves out, each with the value it was recorded with
        (by default ``options_added_later``); readers of a dataset see its configuration with
        them filled in, so that an older recording is continued and judged as it was made."""
        return {k: v for k, v in cls.options_added_later.items() if k not in config}

    @classmethod
    def drawing(cls, config: dict[str, Any]) -> dict[str, Any]:
        """What the report draws under a test trajectory of this task configured with ``config``:
        ``areas`` (name → ((x0, x1, y0, y1), colour)), ``threshold_x`` (a line, or None) and
        ``unit`` (of positions, or None)."""
        return {"areas": {}, "threshold_x": None, "unit": None}

    @property
    @abc.abstractmethod
    def config(self) -> dict[str, Any]:
        """The full configuration, JSON-serialisable; ``type(self)(**config)`` rebuilds the task."""

    @property
    @abc.abstractmethod
    def modes(self) -> tuple[Mode, ...]:
        """The mode table; ``modes[i].id == i``. Without partial automation: one manual mode."""

    @property
    @abc.abstractmethod
    def cycle(self) -> tuple[int, ...]:
        """The mode cycle, starting with the mode an episode begins in."""

    @property
    @abc.abstractmethod
    def state_names(self) -> tuple[str, ...]:
        """Names of the state vector's dimensions, in the order the env returns them and the
        learned policies see them."""

    @property
    def environment_state_names(self) -> tuple[str, ...]:
        """The state dimensions that describe the scene and the task's progress rather than the
        robot (object positions, soil heights, counters), in ``state_names`` order. Datasets
        store them as LeRobot's ``observation.environment_state`` and the rest, the robot's own
        state, as ``observation.state``. Default: none (the whole state is the robot's)."""
        return ()

    @property
    def robot_state_names(self) -> tuple[str, ...]:
        """The state dimensions that are not ``environment_state_names``, in ``state_names`` order."""
        environment = set(self.environment_state_names)
        return tuple(n for n in self.state_names if n not in environment)

    @property
    @abc.abstractmethod
    def action_names(self) -> tuple[str, ...]:
        """Names of the action vector's dimensions."""

    @property
    def action_units(self) -> tuple[str | None, ...]:
        """Unit of each action dimension (``"cm"``, ``"rad/s"``); None where the task does not say."""
        return (None,) * len(self.action_names)

    @property
    @abc.abstractmethod
    def action_policy_inputs(self) -> tuple[str, ...]:
        """State dimensions the learned action policy sees (pick-and-place with PA drops θ)."""

    @property
    def mode_policy_inputs(self) -> tuple[str, ...]:
        """State dimensions the learned mode-switching policy sees."""
        return self.state_names

    @property
    def robot_type(self) -> str | None:
        """What LeRobot records as the dataset's ``robot_type`` (``meta/info.json``): the robot
        that acts. A simulated task's is ``dipa_<task name>``, stable across its variants."""
        return f"dipa_{self.name}"

    @property
    def disturbance_bound(self) -> np.ndarray | None:
        """The largest |ε| per action dimension and step (float32, (A,)), or None for no bound
        beyond the env's action space. A robot's task file states it as a share of the workspace."""
        return None

    @property
    @abc.abstractmethod
    def fps(self) -> int:
        """Control steps per second of simulated time."""

    @property
    @abc.abstractmethod
    def max_steps(self) -> int:
        """Episode step limit."""

    @abc.abstractmethod
    def auto_action(self, mode: int, state: np.ndarray) -> np.ndarray:
        """The automatic policy's action for ``mode`` at ``state`` (float32, shape (A,))."""

    @abc.abstractmethod
    def make_env(self, render_mode: str | None = None):
        """A Gymnasium env of this variant; observations are the state vector."""

    # Derived helpers -----------------------------------------------------------------

    @property
    def partial_automation(self) -> bool:
        return len(self.modes) > 1

    @property
    def manual_modes(self) -> tuple[int, ...]:
        return tuple(m.id for m in self.modes if m.manual)

    def is_manual(self, mode: int) -> bool:
        return self.modes[mode].manual

    def next_mode(self, mode: int) -> int:
        """The mode after ``mode`` in the cycle."""
        i = self.cycle.index(mode)
        return self.cycle[(i + 1) % len(self.cycle)]

    def auto_actions(self, modes: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Batch form of ``auto_action``: zeros on manual modes. Override when vectorisable."""
        out = np.zeros((len(modes), len(self.action_names)), np.float32)
        for t, (m, s) in enumerate(zip(modes, states)):
            if not self.is_manual(int(m)):
                out[t] = self.auto_action(int(m), s)
        return out

    def mode_table(self) -> dict[str, Any]:
        return {"modes": [m.to_dict() for m in self.modes], "cycle": list(self.cycle)}


class ConstantAutomation:
    """For tasks whose automatic modes each apply one fixed action: the subclass sets
    ``_auto_table`` (modes × action dims; rows of manual modes unused). Put it before ``Task``
    in the bases."""

    _auto_table: np.ndarray

    def auto_action(self, mode: int, state: np.ndarray) -> np.ndarray:
        if self.is_manual(mode):
            raise ValueError(f"mode {mode} ({self.modes[mode].name}) is manual")
        return self._auto_table[mode].copy()

    def auto_actions(self, modes: np.ndarray, states: np.ndarray) -> np.ndarray:
        return self._auto_table[np.asarray(modes, np.int64)]
