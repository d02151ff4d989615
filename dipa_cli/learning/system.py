"""A trained system loaded from its checkpoint folder, with a pure-numpy forward pass.

Inference never imports torch: a rollout calls the policies once per control step, and a numpy
forward pass of a 64×64 MLP is far cheaper than a torch call. The checkpoint folder::

    <dir>/
      system.json              what to rebuild: task, method, modes, cycle, input/output names,
                               normalisation, hidden sizes, seed, episode split, file hashes
      action.safetensors       the shared action policy (or action-mode{m}.safetensors, one per
                               manual mode, for S-DIPA(-))
      mode.safetensors         the mode-switching policy (methods with partial automation)
      losses.json              per-network train/val loss per epoch and the best epoch
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load as load_safetensors

from dipa_cli.errors import DipaError
from dipa_cli.learning.normalize import Normalizer
from dipa_cli.tasks.base import Mode

SYSTEM_FILE = "system.json"
LOSSES_FILE = "losses.json"
SYSTEM_FORMAT = "dipa.learned-system"
SYSTEM_FORMAT_VERSION = 1
MODE_NETWORK = "mode"


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def episode_ids(episodes) -> list[int]:
    """Each episode's dataset index, or its position in ``episodes`` when it has none."""
    return [i if ep.index is None else int(ep.index) for i, ep in enumerate(episodes)]


def choose_modes(probs: np.ndarray, current: np.ndarray, cycle: tuple[int, ...],
                 constrained: bool = True) -> np.ndarray:
    """The mode-decoding rule, shared by rollouts and the Σ estimate.

    Constrained: from ``current`` the system may only stay or advance to the next mode of the
    cycle; it advances when the next mode is strictly more probable (a tie stays). Otherwise:
    the arg-max over all modes.
    """
    probs = np.asarray(probs)
    if not constrained:
        return probs.argmax(axis=1)
    current = np.asarray(current, np.int64)
    nxt = _following(tuple(cycle), probs.shape[1])[current]
    rows = np.arange(len(current))
    return np.where(probs[rows, nxt] > probs[rows, current], nxt, current)


@functools.lru_cache(maxsize=None)
def _following(cycle: tuple[int, ...], n_modes: int) -> np.ndarray:
    """mode → the next mode of ``cycle`` (cached: decided once per control step)."""
    following = np.arange(n_modes)
    following[list(cycle)] = cycle[1:] + cycle[:1]
    return following


@dataclass(frozen=True)
class NumpyMLP:
    """One saved network evaluated with numpy: select inputs by name, normalise, the MLP, then
    undo the output normalisation (regression) or return logits (classifier)."""

    input_index: np.ndarray
    input_norm: Normalizer
    weights: tuple[np.ndarray, ...]
    """Per layer, the transposed torch weight, shape (in, out)."""
    biases: tuple[np.ndarray, ...]
    output_norm: Normalizer | None

    @classmethod
    def from_checkpoint(cls, entry: dict[str, Any], tensors: dict[str, np.ndarray],
                        state_names: list[str]) -> "NumpyMLP":
        n_layers = len(entry["hidden"]) + 1
        return cls(
            input_index=np.array([state_names.index(n) for n in entry["inputs"]], np.int64),
            input_norm=Normalizer.from_dict(entry["input_norm"]),
            weights=tuple(np.ascontiguousarray(tensors[f"linears.{i}.weight"].T)
                          for i in range(n_layers)),
            biases=tuple(tensors[f"linears.{i}.bias"] for i in range(n_layers)),
            output_norm=(Normalizer.from_dict(entry["output_norm"])
                         if entry.get("output_norm") else None),
        )

    def raw(self, states: np.ndarray) -> np.ndarray:
        """The network's output before output denormalisation, for (S,) or (T, S) states."""
        h = self.input_norm.normalize(states[..., self.input_index])
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = np.maximum(h @ w + b, 0.0)
        return h @ self.weights[-1] + self.biases[-1]

    def __call__(self, states: np.ndarray) -> np.ndarray:
        out = self.raw(states)
        return out if self.output_norm is None else self.output_norm.denormalize(out)


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


class LearnedSystem:
    """The learned action policy (or policies) and mode-switching policy of one training run.

    States are full state vectors in ``state_names`` order; each network picks its own inputs.
    Without partial automation the system has one manual mode and only an action policy.
    """

    def __init__(self, directory: Path, meta: dict[str, Any], networks: dict[str, NumpyMLP]):
        self.directory = directory
        self.meta = meta
        # network name (action, action-mode{m}, mode) → its numpy forward pass
        self.networks = networks
        self.method: str = meta["method"]
        self.task_name: str = meta["task"]["name"]
        self.modes = tuple(Mode(**m) for m in meta["modes"])
        self.cycle = tuple(meta["cycle"])
        self.manual_modes = tuple(m.id for m in self.modes if m.manual)
        self.state_names: list[str] = meta["state_names"]
        self.action_names: list[str] = meta["action_names"]
        self.seed: int = meta["training"]["seed"]
        self.checkpoint_sha256 = {e["file"]: e["sha256"] for e in meta["networks"].values()}
        # An action network trained on every step (no partial automation) serves the one mode.
        self._action_groups = [(networks[name], tuple(e["modes"] or self.manual_modes))
                               for name, e in meta["networks"].items() if name != MODE_NETWORK]
        self._action_network = {m: net for net, served in self._action_groups for m in served}
        self._mode_network = networks.get(MODE_NETWORK)

    @classmethod
    def load(cls, directory: str | Path) -> "LearnedSystem":
        directory = Path(directory)
        path = directory / SYSTEM_FILE
        if not path.is_file():
            raise DipaError(f"{directory} is not a trained system: {SYSTEM_FILE} is missing")
        meta = json.loads(path.read_text())
        if meta.get("format") != SYSTEM_FORMAT or meta.get("version") != SYSTEM_FORMAT_VERSION:
            raise DipaError(f"{path}: expected format {SYSTEM_FORMAT} version "
                            f"{SYSTEM_FORMAT_VERSION}, found {meta.get('format')} "
                            f"version {meta.get('version')}")
        networks = {}
        for name, entry in meta["networks"].items():
            file = directory / entry["file"]
            if not file.is_file():
                raise DipaError(f"{file} is missing; {SYSTEM_FILE} names it")
            data = file.read_bytes()
            if sha256_hex(data) != entry["sha256"]:
                raise DipaError(f"{file}: sha256 does not match {SYSTEM_FILE}")
            networks[name] = NumpyMLP.from_checkpoint(entry, load_safetensors(data),
                                                      meta["state_names"])
        return cls(directory, meta, networks)

    @property
    def partial_automation(self) -> bool:
        return self._mode_network is not None

    def _check_states(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, np.float32)
        if states.shape[-1] != len(self.state_names):
            raise ValueError(f"states have {states.shape[-1]} dimensions; the system expects "
                             f"{len(self.state_names)} ({', '.join(self.state_names)})")
        return states

    # Mode-switching policy ---------------------------------------------------------------

    def mode_probs(self, states: np.ndarray) -> np.ndarray:
        """(T, S) states → (T, M) mode probabilities (all ones without partial automation)."""
        states = self._check_states(states)
        if self._mode_network is None:
            return np.ones(states.shape[:-1] + (1,), np.float32)
        return _softmax(self._mode_network(states))

    def decide_modes(self, states: np.ndarray, current_modes: np.ndarray,
                     constrained: bool = True) -> np.ndarray:
        """Batch ``decide_mode``: one decision per row, each from its own current mode."""
        return choose_modes(self.mode_probs(states), current_modes, self.cycle, constrained)

    def decide_mode(self, state: np.ndarray, current_mode: int, constrained: bool = True) -> int:
        """The mode for this step. Constrained: stay in ``current_mode`` or advance to the next
        mode of the cycle, whichever is more probable; unconstrained: arg-max over all modes."""
        probs = self.mode_probs(np.asarray(state)[None])[0]
        if not constrained:
            return int(probs.argmax())
        # choose_modes for one row, without its array set-up (a rollout asks once per step)
        following = int(_following(self.cycle, len(probs))[current_mode])
        return following if probs[following] > probs[current_mode] else int(current_mode)

    # Action policy -----------------------------------------------------------------------

    def manual_action(self, state: np.ndarray, mode: int) -> np.ndarray:
        """(S,) state → (A,) action of the action policy serving manual ``mode``."""
        try:
            network = self._action_network[int(mode)]
        except KeyError:
            raise ValueError(f"mode {mode} is not a manual mode of this system "
                             f"(manual: {list(self.manual_modes)})") from None
        return network(self._check_states(state))

    def manual_actions(self, states: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """(T, S) states and (T,) manual modes → (T, A) actions, each row from its mode's
        network."""
        states = self._check_states(states)
        modes = np.asarray(modes, np.int64)
        unknown = sorted(set(np.unique(modes).tolist()) - set(self._action_network))
        if unknown:
            raise ValueError(f"modes {unknown} are not manual modes of this system "
                             f"(manual: {list(self.manual_modes)})")
        out = np.empty((len(states), len(self.action_names)), np.float32)
        for network, served in self._action_groups:
            rows = np.isin(modes, served)
            if rows.any():
                out[rows] = network(states[rows])
        return out
