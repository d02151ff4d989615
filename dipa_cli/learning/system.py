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
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as load_safetensors

from dipa_cli import limits
from dipa_cli.dataset import paths
from dipa_cli.dataset.paths import check_name
from dipa_cli.errors import DipaError
from dipa_cli.learning.normalize import Normalizer
from dipa_cli.learning.policy import Policy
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


def choose_modes(scores: np.ndarray, current: np.ndarray, cycle: tuple[int, ...],
                 constrained: bool = True) -> np.ndarray:
    """The mode-decoding rule, shared by rollouts and the Σ estimate, on (T, M) mode scores:
    the mode network's probabilities or its logits, which rank the modes alike (a rollout step
    reads the logits and skips the softmax).

    Constrained: from ``current`` the system may only stay or advance to the next mode of the
    cycle; it advances when the next mode is strictly more probable (a tie stays). Otherwise:
    the arg-max over all modes.
    """
    scores = np.asarray(scores)
    if not constrained:
        return scores.argmax(axis=1)
    current = np.asarray(current, np.int64)
    nxt = _following(tuple(cycle), scores.shape[1])[current]
    rows = np.arange(len(current))
    return np.where(scores[rows, nxt] > scores[rows, current], nxt, current)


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
        return self._layers(self.input_norm.normalize(states[..., self.input_index]))

    def _layers(self, h: np.ndarray) -> np.ndarray:
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            h = np.maximum(h @ w + b, 0.0)
        return h @ self.weights[-1] + self.biases[-1]

    def _denormalized(self, out: np.ndarray) -> np.ndarray:
        return out if self.output_norm is None else self.output_norm.denormalize(out)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        return self._denormalized(self.raw(states))

    def each(self, states: np.ndarray) -> np.ndarray:
        """The network on each row of (B, S) states exactly as on that row alone. A product of
        many rows may round differently from one of a row; numpy multiplies each (1, K) matrix
        of a C-ordered (B, 1, K) stack by the vector-matrix kernel it uses for a lone row. (Rows
        picked by fancy indexing come out column-ordered, and would take another kernel.)"""
        h = np.ascontiguousarray(self.input_norm.normalize(states[:, self.input_index]))
        return self._denormalized(self._layers(h[:, None, :])[:, 0, :])


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


class LearnedSystem(Policy):
    """The learned action policy (or policies) and mode-switching policy of one training run.

    States are full state vectors in ``state_names`` order; each network picks its own inputs.
    Without partial automation the system has one manual mode and only an action policy.
    """

    lockstep = True

    def __init__(self, directory: Path, meta: dict[str, Any], networks: dict[str, NumpyMLP],
                 system_sha256: str | None = None):
        self.directory = directory
        self.system_sha256 = system_sha256
        """sha256 of the ``system.json`` it was loaded from (which holds every network's sha256)."""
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
        """The system in checkpoint folder ``directory``, every file checked first: it may come
        from another machine. Any problem is one ``DipaError`` line."""
        directory = Path(directory)
        path = directory / SYSTEM_FILE
        raw = paths.read_file(path, MAX_JSON_BYTES,
                                missing=f"{directory} is not a trained system: {SYSTEM_FILE} is missing")
        meta = parse_json(raw, path, SYSTEM_SCHEMA)
        _check_meta(meta, path)
        networks = {name: _load_network(directory, name, entry, meta["state_names"])
                    for name, entry in meta["networks"].items()}
        return cls(directory, meta, networks, system_sha256=sha256_hex(raw))

    def check_fits(self, task) -> None:
        """Refuse (one line) when the system was trained on another task, mode table or
        state/action layout than ``task``'s."""
        problems = []
        if self.task_name != task.name or self.modes != tuple(task.modes):
            problems.append(f"trained on task {self.task_name!r} with modes {[m.name for m in self.modes]}, "
                            f"not {task.name!r} with {[m.name for m in task.modes]}")
        if self.state_names != list(task.state_names):
            problems.append(f"its state names {self.state_names} are not the task's {list(task.state_names)}")
        if self.action_names != list(task.action_names):
            problems.append(f"its action names {self.action_names} are not the task's {list(task.action_names)}")
        if problems:
            raise DipaError(f"{self.directory}: " + "; ".join(problems))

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

    def mode_logits(self, states: np.ndarray) -> np.ndarray:
        """(T, S) states → (T, M) logits of the mode network (all zeros without partial
        automation)."""
        states = self._check_states(states)
        if self._mode_network is None:
            return np.zeros(states.shape[:-1] + (1,), np.float32)
        return self._mode_network(states)

    def mode_probs(self, states: np.ndarray) -> np.ndarray:
        """(T, S) states → (T, M) mode probabilities (all ones without partial automation)."""
        return _softmax(self.mode_logits(states))

    def decide_modes(self, states: np.ndarray, current_modes: np.ndarray,
                     constrained: bool = True) -> np.ndarray:
        """Batch ``decide_mode``: one decision per row, each from its own current mode."""
        return choose_modes(self.mode_logits(states), current_modes, self.cycle, constrained)

    def decide_mode(self, state: np.ndarray, current_mode: int, constrained: bool = True) -> int:
        """The mode for this step. Constrained: stay in ``current_mode`` or advance to the next
        mode of the cycle, whichever is more probable; unconstrained: arg-max over all modes."""
        logits = self.mode_logits(np.asarray(state)[None])[0]
        if not constrained:
            return int(logits.argmax())
        # choose_modes for one row, without its array set-up (a rollout asks once per step)
        following = int(_following(self.cycle, len(logits))[current_mode])
        return following if logits[following] > logits[current_mode] else int(current_mode)

    def decide_modes_each(self, states: np.ndarray, current_modes: np.ndarray,
                          constrained: bool = True) -> np.ndarray:
        """``decide_mode`` for each row of (B, S) states, each row's logits exactly those of the
        row alone: a lock-stepped rollout's episodes come out as if run one by one. (A matrix
        product of many rows, as in ``decide_modes``, may round differently from a row's.)"""
        states = self._check_states(states)
        if self._mode_network is None:
            return np.zeros(len(states), np.int64)
        return choose_modes(self._mode_network.each(states), current_modes, self.cycle, constrained)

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
        return self._actions_by_network(states, modes, NumpyMLP.__call__)

    def manual_actions_each(self, states: np.ndarray, modes: np.ndarray) -> np.ndarray:
        """``manual_action`` for each row of (B, S) states and (B,) manual modes, each row
        exactly as alone (see ``decide_modes_each``)."""
        return self._actions_by_network(states, modes, NumpyMLP.each)

    def _actions_by_network(self, states, modes, run) -> np.ndarray:
        states = self._check_states(states)
        modes = np.asarray(modes, np.int64)
        unknown = sorted(set(modes.tolist()) - set(self._action_network))
        if unknown:
            raise ValueError(f"modes {unknown} are not manual modes of this system "
                             f"(manual: {list(self.manual_modes)})")
        if len(self._action_groups) == 1 and len(states):  # one network for every manual mode
            return run(self._action_groups[0][0], states)
        out = np.empty((len(states), len(self.action_names)), np.float32)
        for network, served in self._action_groups:
            rows = np.isin(modes, served)
            if rows.any():
                out[rows] = run(network, states[rows])
        return out


# Reading a checkpoint: every file may come from another machine ---------------------------

SYSTEM_SCHEMA = "dipa-learned-system.schema.json"
MAX_JSON_BYTES = 64 << 20
"""Larger JSON files are refused unread (a system.json of a 64×64 system is a few kB)."""
MAX_HEADER_BYTES = 1 << 20
"""Largest safetensors header accepted (a dipa network's is a few hundred bytes)."""
_SHOWN = 160


def parse_json(data: bytes, path: Path, schema: str) -> Any:
    """``data`` as strict JSON (no NaN or infinities) matching ``schema/<schema>``."""
    obj = paths.loads_json(data, path)
    errors = sorted(_validator(schema).iter_errors(obj), key=lambda e: list(e.absolute_path))
    if errors:
        where = "/".join(map(str, errors[0].absolute_path)) or "(top)"
        more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
        message = " ".join(errors[0].message.split())
        raise DipaError(f"{path} does not match {schema}: {where}: {message[:_SHOWN]}{more}")
    return obj


@functools.lru_cache(maxsize=None)
def _validator(schema: str):
    from importlib.resources import files

    import jsonschema

    return jsonschema.Draft202012Validator(json.loads(files("dipa_cli.learning").joinpath(schema).read_text()))


def _check_meta(meta: dict[str, Any], path: Path) -> None:
    """The rules of ``system.json`` a schema cannot state."""
    problems = []
    modes = meta["modes"]
    if [m["id"] for m in modes] != list(range(len(modes))):
        problems.append("mode ids are not 0, 1, ... in order")
    if not set(meta["cycle"]) <= set(range(len(modes))):
        problems.append(f"the cycle {meta['cycle']} names modes outside the mode table")
    manual = {m["id"] for m in modes if m["manual"]}
    if not manual:
        problems.append("no mode is manual")
    served: list[int] = []
    for name, entry in meta["networks"].items():
        problems += [f"network {name!r}: {p}" for p in _network_problems(name, entry, meta, manual)]
        if name != MODE_NETWORK:
            served += entry["modes"] or sorted(manual)
    if sorted(served) != sorted(manual):
        problems.append(f"the action networks serve modes {sorted(served)}, not each manual mode "
                        f"{sorted(manual)} once")
    if (MODE_NETWORK in meta["networks"]) != (len(modes) > 1):
        problems.append(f"a mode network is needed exactly when there are several modes "
                        f"(modes: {len(modes)})")
    if problems:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise DipaError(f"{path}: {problems[0][:2 * _SHOWN]}{more}")


def _network_problems(name: str, entry: dict[str, Any], meta: dict[str, Any], manual: set[int]) -> list[str]:
    problems = []
    unknown = sorted(set(entry["inputs"]) - set(meta["state_names"]))
    if unknown:
        problems.append(f"inputs {unknown} are not state names")
    if name == MODE_NETWORK:
        expected_outputs = [m["name"] for m in meta["modes"]]
        if not entry["classifier"] or entry["modes"] is not None or entry["output_norm"] is not None:
            problems.append("the mode network must be a classifier over every step without output_norm")
    else:
        expected_outputs = meta["action_names"]
        if entry["classifier"] or entry["output_norm"] is None:
            problems.append("an action network must be a regression with output_norm")
        if entry["modes"] is not None and not set(entry["modes"]) <= manual:
            problems.append(f"modes {entry['modes']} are not all manual")
    if entry["outputs"] != expected_outputs:
        problems.append(f"outputs {entry['outputs']} are not {expected_outputs}")
    for key, size in (("input_norm", len(entry["inputs"])), ("output_norm", len(entry["outputs"]))):
        norm = entry[key]
        if norm is None:
            continue
        mean, std = np.asarray(norm["mean"], np.float32), np.asarray(norm["std"], np.float32)
        if mean.shape != (size,) or std.shape != (size,):
            problems.append(f"{key} has {len(norm['mean'])} means and {len(norm['std'])} stds, "
                            f"expected {size} of each")
        elif not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
            problems.append(f"{key} is not finite with positive stds in float32")
    return problems


def _load_network(directory: Path, name: str, entry: dict[str, Any], state_names: list[str]) -> NumpyMLP:
    """One network's safetensors file, checked against its ``system.json`` entry before and
    after parsing: a plain name in ``directory``, the exact size its declared shapes take,
    the sha256, then exactly the declared float32 tensors, all finite."""
    check_name(entry["file"], f"{directory / SYSTEM_FILE}: network {name!r} file")
    file = directory / entry["file"]
    dims = [len(entry["inputs"]), *entry["hidden"], len(entry["outputs"])]
    shapes: dict[str, tuple[int, ...]] = {}
    for i, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:])):
        shapes[f"linears.{i}.weight"] = (fan_out, fan_in)
        shapes[f"linears.{i}.bias"] = (fan_out,)
    tensor_bytes = 4 * sum(math.prod(s) for s in shapes.values())
    if tensor_bytes > limits.MAX_NETWORK_BYTES:
        raise DipaError(f"{file}: {SYSTEM_FILE} declares {tensor_bytes} bytes of weights, more than "
                        f"the {limits.MAX_NETWORK_BYTES} dipa reads")
    data = paths.read_file(file, 8 + MAX_HEADER_BYTES + tensor_bytes,
                             missing=f"{file} is missing; {SYSTEM_FILE} names it")
    header = int.from_bytes(data[:8], "little") if len(data) >= 8 else -1
    if not 0 < header <= MAX_HEADER_BYTES or len(data) != 8 + header + tensor_bytes:
        raise DipaError(f"{file} is not the safetensors file of the network {SYSTEM_FILE} declares "
                        f"({len(data)} bytes, header length {header}; its tensors take {tensor_bytes} bytes)")
    if sha256_hex(data) != entry["sha256"]:
        raise DipaError(f"{file}: sha256 does not match {SYSTEM_FILE}")
    try:
        tensors = load_safetensors(data)
    except (SafetensorError, ValueError, TypeError) as err:
        raise DipaError(f"{file} is not a readable safetensors file: {str(err).splitlines()[0][:_SHOWN]}") from None
    if set(tensors) != set(shapes):
        raise DipaError(f"{file} holds tensors {sorted(tensors)}, expected {sorted(shapes)}")
    for key, shape in shapes.items():
        tensor = tensors[key]
        if tensor.dtype != np.float32 or tensor.shape != shape:
            raise DipaError(f"{file}: {key} is {tensor.dtype} {tensor.shape}, expected float32 {shape}")
        if not np.all(np.isfinite(tensor)):
            raise DipaError(f"{file}: {key} holds NaN or infinite weights")
    return NumpyMLP.from_checkpoint(entry, tensors, state_names)
