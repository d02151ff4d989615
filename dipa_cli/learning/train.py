"""Train a learned system on recorded episodes: the action policy (or one per manual mode) and,
with partial automation, the mode-switching policy.

    from dipa_cli.learning import LearnedSystem, TrainConfig, train_system
    result = train_system(episodes, task, get_method("dipa"), TrainConfig(seed=1), Path("k3/seed1"))
    system = LearnedSystem.load(result.out_dir)

What trains on which steps (``network_specs``):
- with partial automation: the action policy on manual steps only, inputs
  ``task.action_policy_inputs`` (one network per manual mode for S-DIPA(-)); the mode policy,
  a classifier over ``task.modes``, on every step, inputs ``task.mode_policy_inputs``;
- without: one action policy on every step, inputs all state dimensions.
Labels are always the operator's clean action. Of a takeover episode (``rollout.takeover``)
only the steps the operator acted on train (``Episode.operator_steps``, the HG-DAgger rule):
there the recorded mode and action are the operator's; elsewhere a learned system acted.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from safetensors.torch import save as save_safetensors

from dipa_cli import limits
from dipa_cli.dataset.episode import Episode
from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.learning.fit import MLPFit, StackedMLPFit
from dipa_cli.learning.networks import MLP
from dipa_cli.learning.normalize import Normalizer
from dipa_cli.learning.system import (
    LOSSES_FILE,
    MODE_NETWORK,
    SYSTEM_FILE,
    SYSTEM_FORMAT,
    SYSTEM_FORMAT_VERSION,
    episode_ids,
    sha256_hex,
)
from dipa_cli.methods import Method
from dipa_cli.tasks.base import Task

DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class TrainConfig:
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of every network (paper, after DART: two layers of 64)."""
    epochs: int = 300
    """Maximum passes over the training steps (paper: 300, with early stopping)."""
    batch_size: int = 256
    """Steps per minibatch."""
    lr: float = 1e-3
    """Adam learning rate."""
    patience: int | None = 20
    """Stop after this many epochs without a lower validation loss; None never stops early.
    Either way the weights of the best validation epoch are kept."""
    val_fraction: float = 0.2
    """Share of *episodes* held out for early stopping (never a split of steps: neighbouring
    steps are near-duplicates). 0 trains on every episode for ``epochs``, keeping the last
    weights."""
    seed: int = 0
    """Seeds the episode split, the weight initialisation and the minibatch order."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu" or "cuda"."""
    threads: int | None = 1
    """torch CPU threads while training (restored afterwards); None keeps torch's setting.
    One is the fastest for these small networks on a shared machine, and float results can
    depend on the thread count."""

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        problems = []
        if not self.hidden or min(self.hidden) < 1:
            problems.append(f"hidden sizes must be positive, got {list(self.hidden)}")
        if self.epochs < 1:
            problems.append(f"epochs must be ≥ 1, got {self.epochs}")
        if self.batch_size < 1:
            problems.append(f"batch_size must be ≥ 1, got {self.batch_size}")
        if not self.lr > 0:
            problems.append(f"lr must be > 0, got {self.lr}")
        if self.patience is not None and self.patience < 1:
            problems.append(f"patience must be ≥ 1 or None, got {self.patience}")
        if not 0 <= self.val_fraction < 1:
            problems.append(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.threads is not None and self.threads < 1:
            problems.append(f"threads must be ≥ 1 or None, got {self.threads}")
        if self.device not in DEVICES:
            problems.append(f"device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        if problems:
            raise DipaError("invalid training configuration: " + "; ".join(problems))


@dataclass(frozen=True)
class NetworkSpec:
    """One network of a learned system: which steps train it, what it reads and predicts."""

    name: str
    modes: tuple[int, ...] | None
    """The modes whose steps train it (and that it serves at inference); None: every step."""
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    classifier: bool

    @property
    def file(self) -> str:
        return f"{self.name}.safetensors"


@dataclass(frozen=True)
class NetworkFit:
    name: str
    file: str
    train_steps: int
    val_steps: int
    epochs_run: int
    best_epoch: int
    """1-based epoch whose weights were kept (the last epoch when there is no validation)."""
    best_val_loss: float | None
    final_train_loss: float


@dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    method: str
    seed: int
    device: str
    train_episodes: list[int]
    val_episodes: list[int]
    validation: str
    """How early stopping was validated, in words (including any fallback taken)."""
    networks: dict[str, NetworkFit]
    seconds: float


@dataclass(frozen=True)
class EpochProgress:
    """One finished epoch of a network (or of a stack of them), for a progress display."""

    network: str
    epoch: int
    epochs: int
    """The epoch limit."""
    train_loss: float
    """The epoch's train loss, the mean over the networks still training."""
    val_loss: float | None
    """Their mean validation loss; None without validation."""
    since_best: int
    """Epochs since the best validation loss, the most among the networks still training."""
    patience: int | None
    training: int
    """Networks of the stack still training after this epoch (1 alone)."""
    networks: int
    """Networks of the stack."""


OnEpoch = Callable[[EpochProgress], None]


def network_specs(task: Task, method: Method) -> list[NetworkSpec]:
    actions = tuple(task.action_names)
    if not method.partial_automation:
        return [NetworkSpec("action", None, tuple(task.state_names), actions, classifier=False)]
    inputs = tuple(task.action_policy_inputs)
    if method.action_policy_per_mode:
        specs = [NetworkSpec(f"action-mode{m}", (m,), inputs, actions, classifier=False)
                 for m in task.manual_modes]
    else:
        specs = [NetworkSpec("action", task.manual_modes, inputs, actions, classifier=False)]
    mode_names = tuple(m.name for m in task.modes)
    return specs + [NetworkSpec(MODE_NETWORK, None, tuple(task.mode_policy_inputs), mode_names,
                                classifier=True)]


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int], str]:
    """Positions of training and validation episodes, and the split in words."""
    everything = list(range(n))
    if val_fraction == 0:
        return everything, [], "none (val_fraction 0): all epochs, last weights kept"
    if n < 2:
        return everything, [], ("none: a single episode cannot be split by episode; "
                                "trained on it for all epochs, last weights kept")
    n_val = min(n - 1, max(1, round(val_fraction * n)))
    order = np.random.default_rng(seed).permutation(n)
    return (sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist()),
            f"{n_val} of {n} episodes held out")


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise DipaError("device 'cuda' requested but torch sees no CUDA device")
    return torch.device(device)


def train_system(episodes: Sequence[Episode], task: Task, method: Method, config: TrainConfig,
                 out_dir: Path, *, selection: dict[str, Any] | None = None,
                 on_epoch: OnEpoch | None = None) -> TrainResult:
    """Train ``method``'s networks on ``episodes`` (all data of iterations 1..k) and write the
    checkpoint folder ``out_dir`` (layout in ``system.py``). ``selection``: how ``episodes``
    were chosen from those iterations when not all of them, recorded as the training's
    ``episode_selection``. ``on_epoch`` is told of every finished epoch."""
    started = time.perf_counter()
    device = check_training(episodes, task, method, config)
    out_dir = _fresh_checkpoint_dir(out_dir)
    split = split_episodes(len(episodes), config.val_fraction, config.seed)
    steps = _Steps.stack(episodes, *split[:2])
    networks: dict[str, tuple] = {}
    with _training_torch(config.threads):
        threads = torch.get_num_threads()
        for spec in network_specs(task, method):
            data = _network_data(spec, task, steps, config, device)
            net = _new_network(spec, config, data)
            curves = _fit(net, data.x, data.y, data.x_val, data.y_val, spec.classifier, config,
                          torch.Generator().manual_seed(data.seed),
                          on_epoch and functools.partial(_tell_epoch, on_epoch, spec.name, config))
            fit, entry, curves, tensors = _network_result(spec, net, data, curves, config)
            write_bytes_atomic(out_dir / spec.file, tensors)
            networks[spec.name] = (fit, entry, curves)
    return _write_checkpoint(out_dir, episodes, task, method, config, device, threads, split, networks,
                             selection, time.perf_counter() - started)


@dataclass(frozen=True)
class TrainJob:
    """One ``train_system`` call of ``train_systems``."""

    episodes: Sequence[Episode]
    config: TrainConfig
    out_dir: Path
    selection: dict[str, Any] | None = None


def train_systems(jobs: Sequence[TrainJob], task: Task, method: Method,
                  on_epoch: OnEpoch | None = None) -> list[TrainResult]:
    """``train_system`` for each job, with the same files byte for byte, training each network
    together with its counterparts of the other jobs as one stack (``fit.StackedMLPFit``: one
    batched product and one optimiser step for all), each keeping its own episodes, split,
    normalisation, initialisation, minibatch order and early stopping. The jobs are typically
    the seeds of ``dipa train`` (same episodes) or of a study's cell (each its own run's
    episodes); jobs whose configurations differ in more than the seed go into separate stacks.
    Everything is checked before anything is written. Each result's ``seconds`` is its share of
    its stack's time. ``on_epoch`` is told of every finished epoch of every stack."""
    devices = [check_training(job.episodes, task, method, job.config) for job in jobs]
    stacks: dict[TrainConfig, list[int]] = {}
    for i, job in enumerate(jobs):
        stacks.setdefault(replace(job.config, seed=0), []).append(i)
    results: list[TrainResult | None] = [None] * len(jobs)
    for members in stacks.values():
        if len(members) == 1:
            job = jobs[members[0]]
            results[members[0]] = train_system(job.episodes, task, method, job.config, job.out_dir,
                                               selection=job.selection, on_epoch=on_epoch)
            continue
        started = time.perf_counter()
        group = [jobs[i] for i in members]
        device, config = devices[members[0]], group[0].config
        dirs = [_fresh_checkpoint_dir(job.out_dir) for job in group]
        splits = [split_episodes(len(job.episodes), job.config.val_fraction, job.config.seed) for job in group]
        steps = [_Steps.stack(job.episodes, *split[:2]) for job, split in zip(group, splits)]
        networks: list[dict[str, tuple]] = [{} for _ in group]
        with _training_torch(config.threads):
            threads = torch.get_num_threads()
            for spec in network_specs(task, method):
                data = [_network_data(spec, task, s, job.config, device) for s, job in zip(steps, group)]
                nets = [_new_network(spec, job.config, d) for job, d in zip(group, data)]
                curves = _fit_stacked(nets, data, spec.classifier, config,
                                      on_epoch and functools.partial(_tell_epoch, on_epoch, spec.name, config))
                for member, job in enumerate(group):
                    fit, entry, curve, tensors = _network_result(spec, nets[member], data[member], curves[member],
                                                                 job.config)
                    write_bytes_atomic(dirs[member] / spec.file, tensors)
                    networks[member][spec.name] = (fit, entry, curve)
        seconds = (time.perf_counter() - started) / len(group)
        for member, i in enumerate(members):
            job = group[member]
            results[i] = _write_checkpoint(dirs[member], job.episodes, task, method, job.config, device, threads,
                                           splits[member], networks[member], job.selection, seconds)
    return results


def _fresh_checkpoint_dir(out_dir: Path) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # An older system.json would vouch for files this run is about to replace.
    (out_dir / SYSTEM_FILE).unlink(missing_ok=True)
    return out_dir


def _write_checkpoint(out_dir: Path, episodes: Sequence[Episode], task: Task, method: Method,
                      config: TrainConfig, device: torch.device, threads: int, split: tuple,
                      networks: dict[str, tuple], selection: dict[str, Any] | None,
                      seconds: float) -> TrainResult:
    """losses.json, then system.json, for networks already written; returns the TrainResult."""
    ids = episode_ids(episodes)
    train_pos, val_pos, validation = split
    meta = {
        "format": SYSTEM_FORMAT,
        "version": SYSTEM_FORMAT_VERSION,
        "method": method.name,
        "task": {"name": task.name, "config": task.config},
        **task.mode_table(),
        "state_names": list(task.state_names),
        "action_names": list(task.action_names),
        "networks": {name: entry for name, (_, entry, _) in networks.items()},
        "training": {
            "seed": config.seed,
            "config": asdict(config),
            "device": device.type,
            "threads": threads,
            "torch": torch.__version__,
            "validation": validation,
            "train_episodes": [ids[i] for i in train_pos],
            "val_episodes": [ids[i] for i in val_pos],
            "iterations": sorted({int(ep.iteration) for ep in episodes}),
            **({"episode_selection": selection} if selection is not None else {}),
        },
    }
    write_bytes_atomic(out_dir / LOSSES_FILE, dumps_json({name: curves for name, (_, _, curves) in networks.items()}))
    # Written last: a folder with a system.json is a complete checkpoint.
    write_bytes_atomic(out_dir / SYSTEM_FILE, dumps_json(meta))
    return TrainResult(out_dir=out_dir, method=method.name, seed=config.seed,
                       device=device.type, train_episodes=meta["training"]["train_episodes"],
                       val_episodes=meta["training"]["val_episodes"], validation=validation,
                       networks={name: fit for name, (fit, _, _) in networks.items()}, seconds=seconds)


# Data ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Steps:
    state: np.ndarray
    action: np.ndarray
    mode: np.ndarray
    in_train: np.ndarray
    in_val: np.ndarray

    @classmethod
    def stack(cls, episodes: Sequence[Episode], train_pos: list[int],
              val_pos: list[int]) -> "_Steps":
        owner = np.repeat(np.arange(len(episodes)), [len(ep) for ep in episodes])
        labelled = np.concatenate([ep.operator_steps for ep in episodes])
        return cls(state=np.concatenate([ep.state for ep in episodes]),
                   action=np.concatenate([ep.action for ep in episodes]),
                   mode=np.concatenate([ep.mode for ep in episodes]),
                   in_train=np.isin(owner, train_pos) & labelled, in_val=np.isin(owner, val_pos) & labelled)


def check_training(episodes: Sequence[Episode], task: Task, method: Method,
                   config: TrainConfig) -> torch.device:
    """Refuse, before anything is written, episodes that do not fit the task or hold NaN or
    infinite values (a dataset from elsewhere may), a method that does not fit it, or a device
    that is not there; returns the device to train on."""
    if not episodes:
        raise DipaError("no episodes to train on")
    if method.partial_automation != task.partial_automation:
        raise DipaError(
            f"method {method.name!r} {'needs' if method.partial_automation else 'excludes'} "
            f"partial automation, but task {task.name!r} has {len(task.modes)} mode(s); "
            f"configure the task {'with' if method.partial_automation else 'without'} it")
    s_dim, a_dim, n_modes = len(task.state_names), len(task.action_names), len(task.modes)
    problems = []
    for i, ep in zip(episode_ids(episodes), episodes):
        if ep.state.ndim != 2 or ep.state.shape[1] != s_dim:
            problems.append(f"episode {i}: state shape {ep.state.shape}, expected (T, {s_dim})")
        if ep.action.shape != (len(ep), a_dim):
            problems.append(f"episode {i}: action shape {ep.action.shape}, "
                            f"expected ({len(ep)}, {a_dim})")
        if len(ep) and (ep.mode.min() < 0 or ep.mode.max() >= n_modes):
            problems.append(f"episode {i}: modes outside 0..{n_modes - 1}")
        for name, values in (("state", ep.state), ("action", ep.action)):
            if not np.all(np.isfinite(values)):
                problems.append(f"episode {i}: {name} holds NaN or infinite values")
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise DipaError("episodes do not fit the task, nothing trained: " + "; ".join(problems[:3]) + more)
    for spec in network_specs(task, method):
        dims = [len(spec.inputs), *config.hidden, len(spec.outputs)]
        size = 4 * sum(a * b + b for a, b in zip(dims, dims[1:]))
        if size > limits.MAX_NETWORK_BYTES:
            raise DipaError(f"the {spec.name} network of hidden sizes {list(config.hidden)} would have {size} bytes "
                            f"of weights, more than the {limits.MAX_NETWORK_BYTES} a checkpoint may hold; train "
                            f"with a smaller --hidden")
    return resolve_device(config.device)


# Training --------------------------------------------------------------------------------

@dataclass(frozen=True)
class _NetworkData:
    """One network's training and validation tensors and its normalisation."""

    x: torch.Tensor
    y: torch.Tensor
    x_val: torch.Tensor | None
    y_val: torch.Tensor | None
    input_norm: Normalizer
    output_norm: Normalizer | None
    seed: int
    """Seeds the weight initialisation and the minibatch order."""


def _network_data(spec: NetworkSpec, task: Task, steps: _Steps, config: TrainConfig,
                  device: torch.device) -> _NetworkData:
    rows = (np.ones(len(steps.mode), bool) if spec.modes is None
            else np.isin(steps.mode, spec.modes))
    train_rows, val_rows = rows & steps.in_train, rows & steps.in_val
    if not train_rows.any():
        raise DipaError(f"network {spec.name!r}: no training steps"
                        + (f" in modes {list(spec.modes)}" if spec.modes else ""))
    columns = [task.state_names.index(name) for name in spec.inputs]
    x = steps.state[:, columns]
    input_norm = Normalizer.fit(x[train_rows])
    x = input_norm.normalize(x)
    if spec.classifier:  # one-hot rows: the training step's (and cross-entropy's) target form
        y, output_norm = np.eye(len(spec.outputs), dtype=np.float32)[steps.mode], None
    else:
        output_norm = Normalizer.fit(steps.action[train_rows])
        y = output_norm.normalize(steps.action)

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)

    has_val = bool(val_rows.any())
    return _NetworkData(tensor(x[train_rows]), tensor(y[train_rows]),
                        tensor(x[val_rows]) if has_val else None, tensor(y[val_rows]) if has_val else None,
                        input_norm, output_norm, zlib.crc32(f"{config.seed}/{spec.name}".encode()))


def _new_network(spec: NetworkSpec, config: TrainConfig, data: _NetworkData) -> MLP:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(data.seed)
        return MLP(len(spec.inputs), len(spec.outputs), config.hidden).to(data.x.device)


def _network_result(spec: NetworkSpec, net: MLP, data: _NetworkData, curves: dict[str, Any],
                    config: TrainConfig) -> tuple:
    """A trained network's NetworkFit, system.json entry, loss curves and file bytes."""
    losses = curves["train"] + (curves["val"] or [])
    if not (all(math.isfinite(v) for v in losses)
            and all(bool(torch.isfinite(p).all()) for p in net.parameters())):
        raise DipaError(f"network {spec.name!r} (seed {config.seed}): training diverged (a NaN or "
                        f"infinite loss or weight); try a smaller --lr")

    # clone: the parameters are views of one flat training buffer, which safetensors refuses
    tensors = save_safetensors({k: v.detach().cpu().clone() for k, v in net.state_dict().items()})
    has_val = data.x_val is not None
    best_val = curves["val"][curves["best_epoch"] - 1] if has_val else None
    fit = NetworkFit(name=spec.name, file=spec.file, train_steps=len(data.x),
                     val_steps=len(data.x_val) if has_val else 0, epochs_run=len(curves["train"]),
                     best_epoch=curves["best_epoch"], best_val_loss=best_val,
                     final_train_loss=curves["train"][-1])
    entry = {
        "file": spec.file,
        "sha256": sha256_hex(tensors),
        "modes": None if spec.modes is None else list(spec.modes),
        "inputs": list(spec.inputs),
        "outputs": list(spec.outputs),
        "hidden": list(config.hidden),
        "classifier": spec.classifier,
        "input_norm": data.input_norm.to_dict(),
        "output_norm": None if data.output_norm is None else data.output_norm.to_dict(),
        "train_steps": fit.train_steps,
        "val_steps": fit.val_steps,
        "epochs_run": fit.epochs_run,
        "best_epoch": fit.best_epoch,
    }
    curves["loss"] = ("cross-entropy (nats)" if spec.classifier
                      else "MSE of the normalised action, mean over dimensions")
    return fit, entry, curves, tensors


def _tell_epoch(on_epoch: OnEpoch, network: str, config: TrainConfig, epoch: int, train_losses: list[float],
                val_losses: list[float], since_best: int, training: int, networks: int) -> None:
    on_epoch(EpochProgress(network, epoch, config.epochs, sum(train_losses) / len(train_losses),
                           sum(val_losses) / len(val_losses) if val_losses else None, since_best, config.patience,
                           training, networks))


def _fit(net: MLP, x: torch.Tensor, y: torch.Tensor, x_val: torch.Tensor | None,
         y_val: torch.Tensor | None, classifier: bool, config: TrainConfig,
         generator: torch.Generator, tell: Callable[..., None] | None = None) -> dict[str, Any]:
    """Adam on shuffled minibatches of tensors already on the device; early stopping on the
    validation loss, restoring the best weights. The train loss of an epoch is the mean
    minibatch loss during it."""
    fit = MLPFit(net, classifier=classifier, lr=config.lr, batch_size=min(config.batch_size, len(x)))
    train_curve: list[float] = []
    val_curve: list[float] = []
    best_loss, best_epoch, best_params = math.inf, 0, None
    for epoch in range(1, config.epochs + 1):
        train_curve.append(fit.epoch(x, y, torch.randperm(len(x), generator=generator).to(x.device)))
        if x_val is None:
            if tell:
                tell(epoch, train_curve[-1:], [], 0, 1, 1)
            continue
        val_curve.append(fit.loss(x_val, y_val))
        stop = False
        if val_curve[-1] < best_loss:
            best_loss, best_epoch = val_curve[-1], epoch
            best_params = fit.params.clone()
        elif config.patience is not None and epoch - best_epoch >= config.patience:
            stop = True
        if tell:
            tell(epoch, train_curve[-1:], val_curve[-1:], epoch - best_epoch, 0 if stop else 1, 1)
        if stop:
            break
    if best_params is None:
        best_epoch = len(train_curve)
    else:
        fit.params.copy_(best_params)
    return {"train": train_curve, "val": val_curve if x_val is not None else None,
            "best_epoch": best_epoch}


def _fit_stacked(nets: list[MLP], data: list[_NetworkData], classifier: bool,
                 config: TrainConfig, tell: Callable[..., None] | None = None) -> list[dict[str, Any]]:
    """``_fit`` for each network at once (``StackedMLPFit``); a network whose patience runs out
    leaves the stack, frozen, while the others go on."""
    fit = StackedMLPFit(nets, [d.x for d in data], [d.y for d in data], classifier=classifier,
                        lr=config.lr, batch_size=config.batch_size, x_val=[d.x_val for d in data],
                        y_val=[d.y_val for d in data])
    generators = [torch.Generator().manual_seed(d.seed) for d in data]
    curves = [{"train": [], "val": [] if d.x_val is not None else None, "best_epoch": 0} for d in data]
    best_loss, best_params = [math.inf] * len(nets), [None] * len(nets)
    for epoch in range(1, config.epochs + 1):
        orders = {p: torch.randperm(len(data[p].x), generator=generators[p]).to(data[p].x.device)
                  for p in fit.active}
        train_losses = fit.epoch(orders)
        val_losses = fit.validation_losses()
        for p, train_loss in train_losses.items():
            curves[p]["train"].append(train_loss)
            if p not in val_losses:
                continue
            curves[p]["val"].append(val_losses[p])
            if curves[p]["val"][-1] < best_loss[p]:
                best_loss[p], curves[p]["best_epoch"] = curves[p]["val"][-1], epoch
                best_params[p] = fit.flat_params(p).clone()
            elif config.patience is not None and epoch - curves[p]["best_epoch"] >= config.patience:
                fit.freeze(p)
        if tell:
            waiting = [epoch - curves[p]["best_epoch"] for p in fit.active if p in val_losses]
            tell(epoch, list(train_losses.values()), list(val_losses.values()), max(waiting, default=0),
                 len(fit.active), len(nets))
        if not fit.active:
            break
    for p in fit.active:
        fit.freeze(p)
    for p, best in enumerate(best_params):
        if best is None:
            curves[p]["best_epoch"] = len(curves[p]["train"])
        else:
            fit.flat_params(p).copy_(best)
    return curves


@contextlib.contextmanager
def _training_torch(threads: int | None):
    """Deterministic kernels and the thread count while training, restoring the caller's
    settings afterwards. warn_only: on CUDA some kernels have no deterministic variant (and
    cuBLAS needs CUBLAS_WORKSPACE_CONFIG); that should warn, not stop a training run."""
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    previous_threads = torch.get_num_threads()
    torch.use_deterministic_algorithms(True, warn_only=True)
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)
        torch.set_num_threads(previous_threads)
