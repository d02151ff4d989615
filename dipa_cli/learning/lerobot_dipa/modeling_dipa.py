"""The ``dipa`` LeRobot policy: the mode-switching policy, the manual action policy and the
task's automatic motions, stepped exactly as ``dipa evaluate`` steps a learned system.

The weights are the system's networks in ``model.safetensors`` (``networks.<name>.linears.<i>``,
the tensors of dipa's own checkpoint files); ``select_action`` runs them through dipa's numpy
forward pass (``LearnedSystem``), so each row of a batch gets the action that system gives
that state alone. The mode each row is in is kept between calls and starts at the cycle's
first mode after ``reset``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import nn

from dipa_cli.errors import DipaError
from dipa_cli.learning.lerobot_dipa.configuration_dipa import DipaConfig
from dipa_cli.learning.system import SYSTEM_SCHEMA, LearnedSystem, NumpyMLP, _check_meta, _validator
from dipa_cli.limits import MAX_NETWORK_BYTES


def network_dims(entry: dict) -> list[int]:
    return [len(entry["inputs"]), *entry["hidden"], len(entry["outputs"])]


class _Network(nn.Module):
    def __init__(self, dims: list[int]):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.requires_grad_(False)


class DipaPolicy(PreTrainedPolicy):
    config_class = DipaConfig
    name = "dipa"

    def __init__(self, config: DipaConfig, **kwargs):
        super().__init__(config)
        meta = config.system
        where = Path(str(config.pretrained_path or "dipa policy")) / "config.json"
        errors = sorted(_validator(SYSTEM_SCHEMA).iter_errors(meta), key=lambda e: list(e.absolute_path))
        if errors:
            problem = " ".join(errors[0].message.split())[:160]
            raise DipaError(f"{where}: system does not match {SYSTEM_SCHEMA}: {problem}")
        _check_meta(meta, where)
        from dipa_cli.tasks import task_from_config

        self.task = task_from_config(config.task_name, config.task_config)
        observed = [n for key in config.state_layout for n in config.state_layout[key]]
        missing = [n for n in meta["state_names"] if n not in observed]
        if missing or len(set(observed)) != len(observed):
            raise DipaError(f"{where}: state_layout must name each dimension once and every state name; "
                            f"{missing[:1] or 'a name twice'}")
        self._state_index = np.array([observed.index(n) for n in meta["state_names"]], np.int64)
        weights = sum(a * b + b for entry in meta["networks"].values()
                      for a, b in zip(network_dims(entry)[:-1], network_dims(entry)[1:]))
        if 4 * weights > MAX_NETWORK_BYTES:
            raise DipaError(f"{where}: the system declares {4 * weights} bytes of weights, more than the "
                            f"{MAX_NETWORK_BYTES} dipa reads")
        self.networks = nn.ModuleDict({name: _Network(network_dims(entry)) for name, entry in meta["networks"].items()})
        if config.robot_targets:
            targets = config.action_feature_names or []
            unobserved = [n for n in targets if n not in observed]
            unsent = [n for n in meta["action_names"] if n not in targets]
            if unobserved or unsent:
                raise DipaError(f"{where}: robot targets need every action feature observed and every action "
                                f"among them; {(unobserved + unsent)[:1]}")
            self._moved = [(targets.index(n), a) for a, n in enumerate(meta["action_names"])]
            self._held = np.array([observed.index(n) for n in targets], np.int64)
        self._system: LearnedSystem | None = None
        self._modes: np.ndarray | None = None

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        # every network tensor must be in the file: a missing one would leave random weights
        return super()._load_as_safetensor(model, model_file, map_location, True)

    def system(self) -> LearnedSystem:
        """dipa's learned system of these weights (built once, after loading)."""
        if self._system is None:
            meta = self.config.system
            networks = {}
            for name, entry in meta["networks"].items():
                tensors = {k: v.detach().cpu().numpy().astype(np.float32, copy=True)
                           for k, v in self.networks[name].state_dict().items()}
                if not all(np.all(np.isfinite(t)) for t in tensors.values()):
                    raise DipaError(f"dipa policy: network {name!r} holds NaN or infinite weights")
                networks[name] = NumpyMLP.from_checkpoint(entry, tensors, meta["state_names"])
            system = LearnedSystem(Path(str(self.config.pretrained_path or ".")), meta, networks)
            system.check_fits(self.task)
            self._system = system
        return self._system

    def reset(self):
        self._modes = None

    def get_optim_params(self) -> dict:
        return {}

    def forward(self, batch):
        raise NotImplementedError("a dipa policy is trained by `dipa train`, then exported with `dipa export-policy`")

    def observed(self, batch) -> np.ndarray:
        """The (B, N) observation vectors of ``state_layout``, side by side."""
        return np.concatenate([batch[key].detach().cpu().numpy().astype(np.float32).reshape(len(batch[key]), -1)
                               for key in self.config.state_layout], axis=1)

    @torch.no_grad()
    def select_action(self, batch, **kwargs) -> torch.Tensor:
        system, task = self.system(), self.task
        observed = self.observed(batch)
        states = np.ascontiguousarray(observed[:, self._state_index])
        if self._modes is None or len(self._modes) != len(states):
            self._modes = np.full(len(states), task.cycle[0], np.int64)
        if system.partial_automation:
            self._modes = np.asarray(system.decide_modes_each(states, self._modes, self.config.constrained), np.int64)
        actions = np.zeros((len(states), len(system.action_names)), np.float32)
        manual = np.array([task.is_manual(int(m)) for m in self._modes])
        if manual.any():
            actions[manual] = system.manual_actions_each(states[manual], self._modes[manual])
        for row in np.flatnonzero(~manual):
            actions[row] = task.auto_action(int(self._modes[row]), states[row])
        if self.config.robot_targets:
            actions = self._robot_targets(observed, actions)
        return torch.from_numpy(actions)

    def _robot_targets(self, observed: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Where the robot is plus the dipa action, as dipa's robot env sends it."""
        task = self.task
        targets = observed[:, self._held].astype(np.float64)
        change = np.clip(actions.astype(np.float64), -task.max_step, task.max_step)
        for column, a in self._moved:
            targets[:, column] = np.clip(targets[:, column] + change[:, a], task.low[a], task.high[a])
        return targets.astype(np.float32)

    def predict_action_chunk(self, batch, **kwargs) -> torch.Tensor:
        return self.select_action(batch)[:, None]
