"""``train_iteration`` and ``update_disturbance_iteration``: Alg. 1's learning steps, reading
episodes from a dipa dataset and storing checkpoints and Σ with it, so the folder can move to
another machine and the loop continue there.

    dipa train --dataset datasets/pick_place-dipa-n1 --iter 1
    dipa update-disturbance --dataset datasets/pick_place-dipa-n1 --iter 1
"""

from __future__ import annotations

import contextlib
import json
import shlex
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dipa_cli.dataset import DipaDataset
from dipa_cli.errors import DipaError
from dipa_cli.methods import DEFAULT_OR_DECODING, Method, check_or_decoding, get_method


@dataclass
class TrainIterationConfig:
    dataset: Path
    """Dataset folder; the seeds become one checkpoint set of iteration k
    (``<dataset>/dipa/policies/iter-<k>/``, see ``learning.checkpoints``)."""
    iteration: int
    """Train on all episodes of iterations 1..k."""
    seeds: int = 3
    """Number of training seeds."""
    first_seed: int = 0
    """Seeds are first_seed, first_seed + 1, ..."""
    method: str | None = None
    """Method; default: the one the dataset was collected for."""
    train: dict = field(default_factory=dict)
    """``TrainConfig`` fields (epochs, hidden, batch_size, lr, patience, val_fraction, device)."""
    successful_only: bool = False
    """Leave out the episodes whose ``meta/dipa.json`` entry says they failed (botched or
    timed-out demonstrations); recorded in each checkpoint's training metadata."""
    force: bool = False
    """Replace iteration k's checkpoint set even when later iterations were built on it (their
    episodes collected with Σ_{k+1} estimated from it, or driven by it); refused otherwise."""

    def __post_init__(self):
        if self.seeds < 1:
            raise DipaError(f"--seeds must be ≥ 1, got {self.seeds}")
        if self.first_seed < 0:
            raise DipaError(f"--first-seed must be ≥ 0, got {self.first_seed}")


def dataset_task_and_method(ds: DipaDataset, method_name: str | None) -> tuple[object, Method]:
    """The dataset's task (rebuilt from its stored configuration) and method."""
    from dipa_cli.dataset.metadata import missing_task_advice
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import load_task

    advice = missing_task_advice(ds)
    if advice:
        raise DipaError(advice)
    name = method_name or ds.method
    if name is None:
        raise DipaError(f"{ds.root} records no method; choose one at its first training, which records it: "
                        f"`dipa train --dataset {shlex.quote(str(ds.root))} --iter 1 --method dipa` "
                        f"(see `dipa methods`)")
    if method_name and ds.method and method_name != ds.method:
        raise DipaError(f"{ds.root} was collected for {ds.method}, not {method_name}")
    try:
        method = get_method(name)
        task = load_task(ds.task_name, **ds.task_config)
    except TaskConfigError as err:
        raise DipaError(str(err)) from None
    return task, method


def _check_iteration(ds: DipaDataset, k: int) -> None:
    if k not in ds.iterations:
        have = ", ".join(map(str, ds.iterations)) or "none"
        raise DipaError(f"{ds.root} has no episodes of iteration {k} (iterations: {have}); next run "
                        + "; ".join(f"`{c}`" for c in _commands_to_collect(ds, min(set(range(1, k + 1))
                                                                                  - set(ds.iterations)))))


def _check_not_built_on(ds: DipaDataset, k: int) -> None:
    """Refuse to replace iteration k's set once Σ_{k+1} was estimated from it or a later
    iteration collected: what they hold would no longer follow from iteration k's policies."""
    from dipa_cli.learning.checkpoints import set_seeds

    later = sorted(i for i in ds.iterations if i > k)
    estimated = any(e["iteration"] == k + 1 and e.get("provenance", {}).get("source") == "estimate"
                    for e in ds.sigma_history)
    if set_seeds(ds.root, k) and (later or estimated):
        built = (f"iteration {', '.join(map(str, later))}'s episodes" if later else "") \
            + (" and " if later and estimated else "") + (f"Σ_{k + 1}" if estimated else "")
        raise DipaError(f"{ds.root}: {built} came from iteration {k}'s current policies; training iteration {k} "
                        f"again would replace them under what was built on them. Pass --force to replace them "
                        f"anyway, or train a copy of the dataset")


def _commands_to_collect(ds: DipaDataset, m: int) -> list[str]:
    """The dipa commands that collect iteration m of ``ds`` from where it stands."""
    from dipa_cli.learning.checkpoints import set_seeds

    root = shlex.quote(str(ds.root))
    commands = []
    method = get_method(ds.method) if ds.method else None
    if m > 1 and method is not None and method.disturbance and ds.sigma(m) is None:
        if not set_seeds(ds.root, m - 1):
            commands.append(f"dipa train --dataset {root} --iter {m - 1}")
        commands.append(f"dipa update-disturbance --dataset {root} --iter {m - 1}")
    options = _options_to_collect(ds, method) if method is not None else {}
    options = "".join(f" --option {shlex.quote(f'{k}={v if isinstance(v, str) else json.dumps(v)}')}"
                      for k, v in options.items())
    method_option = f" --method {ds.method}" if ds.method and ds.method != "dipa" else ""
    commands.append(f"dipa collect --task {ds.task_name} --dataset {root} --iter {m}{method_option}{options}")
    return commands


def _options_to_collect(ds: DipaDataset, method: Method) -> dict:
    """Few task options under which collect configures the dataset's task as recorded: one at a
    time, the one that leaves the fewest keys different (n_objects sets max_steps too)."""
    from dipa_cli.rollout.collect import resolve_task

    def differing(options: dict) -> list[str]:
        try:
            config = json.loads(json.dumps(resolve_task(ds.task_name, options, method).config))
        except DipaError:
            return [k for k in ds.task_config if k not in options]
        return sorted(k for k in config.keys() | ds.task_config.keys() if config.get(k) != ds.task_config.get(k))

    options: dict = {}
    left = differing(options)
    while candidates := [k for k in left if k not in options]:
        key = min(candidates, key=lambda k: len(differing({**options, k: ds.task_config.get(k)})))
        options[key] = ds.task_config.get(key)
        left = differing(options)
    return options


def train_iteration(config: TrainIterationConfig, progress: Callable[[object], None] | None = None,
                    on_epoch: Callable[[object], None] | None = None) -> list:
    """Train one system per seed on iterations 1..k and make them iteration k's checkpoint set
    in one switch, replacing the previous set only once every seed is written; returns the
    ``TrainResult``s (``out_dir`` in the new set). Everything is checked before anything is
    written, and a training that fails or is killed leaves the previous set as it was. The
    seeds' networks train as one stack (``learning.train.train_systems``), each exactly as alone;
    ``on_epoch`` is told of each of its epochs (``learning.train.EpochProgress``)."""
    return train_iterations([config], progress, on_epoch)[0]


def train_iterations(configs: Sequence[TrainIterationConfig],
                     progress: Callable[[object], None] | None = None,
                     on_epoch: Callable[[object], None] | None = None) -> list[list]:
    """``train_iteration`` for several datasets at once (the runs of a study's cell), their
    networks trained as stacks across datasets and seeds where task, method and training
    configuration agree; every dataset is checked before any is written, and each gets its new
    set only once every dataset's seeds are written. Returns each dataset's results."""
    from dipa_cli.learning.checkpoints import check_writable, new_set, policies_dir

    if len({Path(c.dataset).resolve() for c in configs}) != len(configs):
        raise DipaError("a dataset can be trained once per call")
    with contextlib.ExitStack() as datasets:
        prepared = []
        for config in configs:
            # the lock keeps two trainings apart
            ds = datasets.enter_context(DipaDataset.open(config.dataset, write=True))
            _check_iteration(ds, config.iteration)
            if not config.force:
                _check_not_built_on(ds, config.iteration)
            task, method = dataset_task_and_method(ds, config.method)
            # torch, only once the cheap checks above passed
            from dipa_cli.learning.train import TrainConfig, TrainJob, check_training, train_systems

            seeds = range(config.first_seed, config.first_seed + config.seeds)
            train_configs = [TrainConfig(seed=seed, **config.train) for seed in seeds]
            episodes = ds.episodes(range(1, config.iteration + 1))
            selection = None
            if config.successful_only:
                failed = [ep.index for ep in episodes if not ep.success]
                episodes = [ep for ep in episodes if ep.success]
                if not episodes:
                    raise DipaError(f"{ds.root} has no successful episodes in iterations 1..{config.iteration} "
                                    f"to train on; train without --successful-only")
                selection = {"successful_only": True, "left_out_episodes": failed}
            check_training(episodes, task, method, train_configs[0])
            check_writable(ds.root, config.iteration)
            prepared.append((ds, task, method, train_configs, episodes, selection))
        results: list[list] = [[] for _ in configs]
        with contextlib.ExitStack() as sets:  # every set is published as this block ends without an error
            stacks: dict[tuple, tuple] = {}
            for position, (ds, task, method, train_configs, episodes, selection) in enumerate(prepared):
                sweep_leftovers(ds)
                staged = sets.enter_context(new_set(ds.root, configs[position].iteration))
                key = (task.name, json.dumps(task.config, sort_keys=True, default=str), method.name)
                _, _, jobs = stacks.setdefault(key, (task, method, []))
                jobs += [(position, TrainJob(episodes, c, staged.seed_dir(c.seed), selection), staged)
                         for c in train_configs]
            for task, method, jobs in stacks.values():
                trained = train_systems([job for _, job, _ in jobs], task, method, on_epoch)
                for (position, _, staged), result in zip(jobs, trained):
                    results[position].append((result, staged))
                    if progress:
                        progress(result)
        for config, (ds, _, method, *_) in zip(configs, prepared):
            ds.record_artifacts(policies_dir(ds.root, config.iteration))
            if ds.method is None:  # a dataset imported or labelled: its first training chooses the method
                ds.record_method(method.name)
    return [[replace(r, out_dir=staged.published / r.out_dir.name) for r, staged in done] for done in results]


def sweep_leftovers(ds: DipaDataset) -> None:
    """Remove what killed trainings left and replaced sets no reader holds (the caller holds
    the writer lock), and record the folders changed in the manifest at once: a training that
    then fails leaves a consistent dataset."""
    from dipa_cli.learning.checkpoints import sweep

    for folder in sweep(ds.root):
        ds.record_artifacts(folder)


def record_unlisted_checkpoints(root: Path) -> None:
    """List in the manifest the checkpoints a training published but was killed before
    recording (between its set's switch and its manifest commit), so a resumed study's datasets
    verify; nothing is opened for writing when the manifest already names every file."""
    from dipa_cli.artifacts import POLICIES_DIR
    from dipa_cli.dataset import manifest

    if not (Path(root) / "meta" / "info.json").exists():
        return
    listed = {rel for rel in manifest.load(root) or {} if rel.startswith(f"{POLICIES_DIR.as_posix()}/")}
    present = {rel for rel in manifest.files_under(root, POLICIES_DIR) if manifest.is_covered(rel)}
    if listed == present:
        return
    with DipaDataset.open(root, write=True) as ds:
        sweep_leftovers(ds)
        ds.record_artifacts(ds.root / POLICIES_DIR)


def _training_config_of(system):
    """The ``TrainConfig`` a loaded system was trained with (its system.json may come from
    elsewhere: refused in one line when it does not make one)."""
    from dipa_cli.learning.train import TrainConfig

    stored = system.meta["training"]["config"]
    try:
        return TrainConfig(**{k: (tuple(v) if k == "hidden" else v) for k, v in stored.items()})
    except (TypeError, ValueError) as err:
        raise DipaError(f"{system.directory / 'system.json'}: its training config cannot be used "
                        f"again ({err})") from None


@dataclass
class DisturbanceConfig:
    dataset: Path
    iteration: int
    """Use the iteration-k policies on the iteration-k data; writes Σ_{k+1}."""
    mask: str | None = None
    """Σ mask (``methods.SIGMA_MASKS``); default: the method's."""
    full_covariance: bool = False
    """Estimate a full covariance instead of per-dimension variances."""
    held_out: bool = False
    """Cross-fit by episode instead of the paper's in-sample estimate (trains fold models)."""
    folds: int = 5
    or_decoding: str = DEFAULT_OR_DECODING
    """How o^R is decoded on the recorded episodes (``methods.OR_DECODINGS``)."""
    method: str | None = None

    def __post_init__(self):
        check_or_decoding(self.or_decoding)


def update_disturbance_iteration(config: DisturbanceConfig):
    """Estimate Σ_{k+1} from iteration k's checkpoint set, record it in the dataset's Σ history
    with provenance (the set and each seed's system.json sha256); return it."""
    from dipa_cli.learning.checkpoints import CROSSFIT_DIR, load_set, new_crossfit, policies_dir
    from dipa_cli.learning.crossfit import crossfit_sigma
    from dipa_cli.learning.disturbance import update_disturbance

    with DipaDataset.open(config.dataset, write=True) as ds:
        _check_iteration(ds, config.iteration)
        task, method = dataset_task_and_method(ds, config.method)
        if not method.disturbance:
            raise DipaError(f"method {method.name} injects no disturbance; Σ stays 0 (collect the next "
                            f"iteration directly)")
        policy_set = load_set(ds.root, config.iteration, task)
        held_out = {}
        if config.held_out:
            train_config = _training_config_of(policy_set.systems[0])
            sweep_leftovers(ds)
            with new_crossfit(ds.root, config.iteration, before_replacing=ds.forget_artifacts) as staging:
                estimate = crossfit_sigma(ds.episodes(range(1, config.iteration + 1)), task, method, train_config,
                                          staging, seeds=policy_set.seeds, folds=config.folds,
                                          score_iteration=config.iteration, mask=config.mask,
                                          full_covariance=config.full_covariance, decoding=config.or_decoding)
            crossfit = policies_dir(ds.root, config.iteration) / CROSSFIT_DIR
            ds.record_artifacts(crossfit)
            held_out = {"crossfit_dir": crossfit.relative_to(ds.root).as_posix()}
        else:
            estimate = update_disturbance(list(policy_set.systems), ds.episodes([config.iteration]), task, method,
                                          mask=config.mask, full_covariance=config.full_covariance,
                                          decoding=config.or_decoding)
        provenance = {
            "source": "estimate", "method": method.name, "mask": estimate.mask,
            "estimate": "held-out" if config.held_out else "in-sample",
            **policy_set.provenance(ds.root), **held_out,
            "steps": int(estimate.steps), "mode_error_steps": int(estimate.mode_error_steps),
            "action_error_part": np.asarray(estimate.action_error_part).tolist(),
            "mode_error_part": np.asarray(estimate.mode_error_part).tolist(),
            "targets": estimate.targets,
            "timing_slip_part": (None if estimate.timing_slip_part is None
                                 else np.asarray(estimate.timing_slip_part).tolist()),
            "timing_slip_steps": int(estimate.timing_slip_steps),
            "wrong_mode_distances": estimate.wrong_mode_distances,
            "wrong_modes": estimate.wrong_modes,
            "or_decoding": config.or_decoding,
            "constrained_modes": config.or_decoding != "free",
            "estimator": {k: v for k, v in estimate.provenance.items() if k != "episodes"},
        }
        ds.set_sigma(config.iteration + 1, estimate.sigma, full_covariance=config.full_covariance,
                     provenance=provenance)
        return estimate
