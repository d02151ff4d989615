"""``collect``: record operator demonstrations for DIPA iteration k into a dataset.

    dipa collect --task pick_place --iter 1 --episodes 10 --objects 2
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dipa_cli import limits
from dipa_cli.dataset import DatasetSpec, DipaDataset, Episode, layout, paths, rules, video
from dipa_cli.dataset.storage import recover_if_unlocked
from dipa_cli.dataset.validate import check_valid
from dipa_cli.errors import DatasetError, DipaError
from dipa_cli.limits import check_range
from dipa_cli.methods import Method, Takeover, get_method
from dipa_cli.rollout.episode import Disturbance, run_operator_episode
from dipa_cli.rollout.seeding import episode_seed
from dipa_cli.rollout.takeover import check_gate_operator, run_takeover_episode
from dipa_cli.tasks.base import TaskConfigError


@dataclass
class CollectConfig:
    task: str
    """Task name (see ``dipa tasks``)."""
    iteration: int
    """DIPA iteration k; its episodes are collected with Σ_k."""
    dataset: Path
    """Dataset folder; created on first use."""
    episodes: int = 10
    """Episodes to add to iteration k."""
    operator: str = "scripted"
    """Operator backend (see ``dipa operators``)."""
    operator_options: dict[str, Any] = field(default_factory=dict)
    """Keyword options of the operator, e.g. ``{"events": "presses.json"}`` for ``human``."""
    method: str = "dipa"
    """Method the data is for: decides partial automation and disturbance."""
    task_options: dict[str, Any] = field(default_factory=dict)
    """Task options such as ``n_objects`` and ``threshold``."""
    seed: int = 0
    """Root seed; the same seed gives the same dataset."""
    commit_every_s: float = 2.0
    """Commit finished episodes at least this often (seconds); human operators commit every episode."""
    takeover_margin: float | None = None
    """A takeover method's margin (action units) [default: the method's, ``methods.TAKEOVER_MARGIN``]."""
    handback_steps: int | None = None
    """A takeover method's hand-back steps [default: the method's, ``methods.HANDBACK_STEPS``]."""
    cameras: tuple[str, ...] = ()
    """Views of the task to record as video features ``observation.images.<name>`` (see ``Task.cameras``)."""
    camera_size: tuple[int, int] = (128, 128)
    """Width and height of the camera frames."""
    camera_codec: str | None = None
    """The encoder of the camera streams (``video.CODECS``); None: the dataset's, or LeRobot's
    default for a new one."""

    def __post_init__(self):
        check_range("--iter", self.iteration, 1, limits.MAX_ITERATIONS)
        check_range("--episodes", self.episodes, 1, limits.MAX_EPISODES)
        check_range("--seed", self.seed, 0, limits.MAX_SEED)
        if not (isinstance(self.commit_every_s, (int, float)) and 0 <= self.commit_every_s < float("inf")):
            raise DipaError(f"--commit-every must be a number of seconds ≥ 0, got {self.commit_every_s!r}")
        if self.takeover_margin is not None or self.handback_steps is not None:
            method = get_method(self.method)
            if method.takeover is None:
                raise DipaError(f"method {method.name} collects without takeover; a takeover margin or "
                                f"hand-back steps do not apply")
            self._gate(method)  # checked at iteration 1 too, where no gate runs
        self.cameras = tuple(self.cameras)
        if len(set(self.cameras)) != len(self.cameras):
            raise DipaError(f"--camera names a camera twice: {','.join(self.cameras)}")
        if self.cameras:
            video.check_frame_size(*self.camera_size)
        if self.camera_codec is not None:
            if not self.cameras:
                raise DipaError("--camera-codec encodes the --camera streams; give --camera too")
            if self.camera_codec not in video.CODECS:
                raise DipaError(f"--camera-codec must be one of {', '.join(video.CODECS)}; got {self.camera_codec!r}")

    def takeover_config(self) -> Takeover | None:
        """How iteration k is gated: None for the operator alone (iteration 1, or a method
        without takeover)."""
        method = get_method(self.method)
        if method.takeover is None or self.iteration < 2:
            return None
        return self._gate(method)

    def _gate(self, method: Method) -> Takeover:
        return replace(method.takeover, **{k: v for k, v in (("margin", self.takeover_margin),
                                                               ("handback_steps", self.handback_steps))
                                            if v is not None})


@dataclass
class CollectSummary:
    dataset: Path
    iteration: int
    episodes: int
    frames: int
    successes: int
    manual_steps: int
    sigma: list
    seconds: float
    operator: dict[str, str]
    """Who demonstrated: ``{"kind", "id"}`` as each episode's ``meta/dipa.json`` entry has it."""
    takeover_steps: int | None = None
    """Steps the operator acted on in takeover episodes; None when the operator demonstrated."""

    @property
    def steps_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds else float("nan")


def resolve_task(name: str, options: dict[str, Any], method: Method):
    """The configured task for ``method`` (partial automation on or off)."""
    from dipa_cli.tasks.registry import load_task

    wanted = options.get("partial_automation", method.partial_automation)
    if not isinstance(wanted, bool):
        raise DipaError(f"the task option partial_automation must be true or false, got {wanted!r}")
    if wanted != method.partial_automation:
        raise DipaError(f"method {method.name} {'needs' if method.partial_automation else 'excludes'} partial "
                        f"automation; the task option partial_automation={options['partial_automation']} "
                        "contradicts it")
    try:
        return load_task(name, **{**options, "partial_automation": method.partial_automation})
    except TaskConfigError as err:
        raise DipaError(str(err)) from None


def open_for_collection(root: Path, task, method: Method, cameras: dict[str, tuple[int, int]] | None = None,
                        camera_codec: str | None = None) -> DipaDataset:
    """Open ``root`` for writing, creating it for ``task`` and ``method`` (and ``cameras``, name →
    (height, width)) when it does not exist; refuses a dataset recorded for another task
    configuration, method, set of cameras or camera codec."""
    cameras = cameras or {}
    if not (root / layout.INFO).exists() and (root / layout.JOURNAL).is_file():
        recover_if_unlocked(root)  # a creation killed after its commit landed: the dataset is there
    if not (root / layout.INFO).exists():
        return DipaDataset.create(root, DatasetSpec.from_task(task, method=method.name,
                                                              takeover=method.takeover is not None),
                                  cameras=cameras)
    check_valid(root, frames=False)  # appending must not extend what validate rejects
    ds = DipaDataset.open(root, write=True)
    wanted = json.loads(json.dumps(task.config))
    problem = None
    if ds.method != method.name:
        problem = f"{root} was collected for method {ds.method}, not {method.name}; use another --dataset"
    elif ds.task_name != task.name:
        problem = f"{root} holds task {ds.task_name}, not {task.name}; use another --dataset"
    elif ds.task_config != wanted:
        keys = sorted(k for k in ds.task_config.keys() | wanted.keys() if ds.task_config.get(k) != wanted.get(k))
        differ = "; ".join(f"{k} {json.dumps(ds.task_config.get(k))} there, {json.dumps(wanted.get(k))} asked"
                           for k in keys)
        same = " ".join(f"--option {k}={v if isinstance(v := ds.task_config[k], str) else json.dumps(v)}"
                        for k in keys if k in ds.task_config)
        problem = (f"{root} holds task {task.name} with other options ({differ}): collect with the dataset's "
                   f"({same}) or use another --dataset")
    elif (have := {key[len(layout.IMAGES):]: ds.camera_shape(key)[:2] for key in ds.video_keys}) != cameras:
        problem = (f"{root} records {_describe_cameras(have)}, not {_describe_cameras(cameras)}; "
                   f"collect with the same --camera and --camera-size, or use another --dataset")
    elif camera_codec is not None and ds.camera_codec not in (None, camera_codec):
        problem = (f"{root} encodes its cameras with {ds.camera_codec}, not {camera_codec}; collect with "
                   f"--camera-codec {ds.camera_codec} (or without it), or use another --dataset")
    else:
        problem = _unreadable_video(ds)
    if problem:
        ds.close()
        raise DipaError(problem)
    return ds


def _unreadable_video(ds: DipaDataset) -> str | None:
    """The first video file of ``ds`` that does not open as a video, with what to do (``check_valid``
    before an append reads no video; a collection would append to a dataset that no longer plays)."""
    for key in ds.video_keys:
        for number in layout.video_numbers(ds.root, key):
            rel = layout.video_path(key, number).as_posix()
            try:
                video.probe(paths.inside(ds.root, rel, "the dataset"), rel)
            except DatasetError as err:
                return (f"{err}; nothing was recorded: restore the file from a copy, or drop the episodes that "
                        f"play from it with `dipa dataset drop-episodes --dataset {ds.root}`")
    return None


def _describe_cameras(cameras: dict[str, tuple[int, int]]) -> str:
    if not cameras:
        return "no cameras"
    return "cameras " + ", ".join(f"{name} at {w}×{h}" for name, (h, w) in cameras.items())


def sigma_for_iteration(ds: DipaDataset, k: int, method: Method) -> np.ndarray:
    """Σ_k from the dataset's history, checking that iteration k may be collected now."""
    last = max(ds.iterations, default=0)
    if k > last + 1:
        raise DipaError(f"iteration {k} cannot be collected: the dataset's last iteration is {last}; "
                        f"collect --iter {last + 1} first")
    sigma = ds.sigma(k)
    if sigma is not None:
        return sigma
    if method.disturbance:
        raise DipaError(f"Σ_{k} has not been estimated; run `dipa train --dataset {ds.root} --iter {k - 1}` and "
                        f"`dipa update-disturbance --dataset {ds.root} --iter {k - 1}` first")
    zero = np.zeros(len(ds.action_names))
    ds.set_sigma(k, zero, full_covariance=False, provenance={"source": "initial", "method": method.name})
    return zero


def collect(config: CollectConfig, progress: Callable[[Episode, int], None] | None = None) -> CollectSummary:
    """Run ``config.episodes`` operator episodes with Σ_k on manual steps and append them.
    ``progress(episode, committed)`` follows each recorded episode with the number of this
    call's episodes committed so far (recorded ones wait up to ``commit_every_s``)."""
    from dipa_cli.operators.registry import load_operator

    method = get_method(config.method)
    task = resolve_task(config.task, config.task_options, method)
    unknown = [name for name in config.cameras if name not in task.cameras]
    if unknown:
        raise DipaError(f"task {task.name} has no camera {unknown[0]!r}; "
                        f"its cameras: {', '.join(task.cameras) or 'none'}")
    operator = load_operator(config.operator, task, **config.operator_options)  # bad options: before any write
    problems = rules.provenance_problems(operator_kind=operator.kind, operator_id=operator.id)
    if problems:
        raise DipaError(f"--operator {config.operator}: {problems[0]}")
    if config.takeover_config() is not None:
        check_gate_operator(operator)
    root = Path(config.dataset)
    undo = None if (root / layout.INFO).exists() else undo_new_folder(root)
    # only a dataset this call created is its to take back: another collect may be creating the same one
    created: list[bool] = []
    try:
        return _collect(config, method, task, operator, root, progress, created)
    except TaskConfigError as err:  # a robot that does not match its task file
        if undo and created and not _holds_episodes(root):
            undo()
        raise DipaError(str(err)) from None
    except BaseException:
        if undo and created and not _holds_episodes(root):
            undo()
        raise


def undo_new_folder(root: Path) -> Callable[[], None] | None:
    """How to take back a dataset about to be created at ``root``: remove what this call
    creates (``root`` and any missing folder above it), or empty ``root`` if it is an empty
    folder now; None when ``root`` holds something already (creation will refuse it)."""
    if root.is_dir():
        if any(root.iterdir()):
            return None

        def empty_again() -> None:
            for p in list(root.iterdir()):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()

        return empty_again
    if root.exists() or root.is_symlink():
        return None
    top = root
    while not top.parent.exists() and top.parent != top:
        top = top.parent
    return lambda: shutil.rmtree(top, ignore_errors=True)


class CameraStreams:
    """Each recorded episode's camera frames go to an encoding process per camera as soon as the
    episode ends, so encoding overlaps the next episodes; at a commit, the episodes carry
    their streams encoded (``Episode.videos``: one file per camera holding the batch)."""

    def __init__(self, keys: list[str], fps: int, folder: Path, codec: str):
        self.fps = fps
        self.encoders = {key: video.BackgroundEncoder(fps, folder, codec) for key in keys}

    def close(self) -> None:
        for encoder in self.encoders.values():
            encoder.close()

    def add(self, ep: Episode) -> None:
        for key, encoder in self.encoders.items():
            encoder.add(ep.images.pop(key))

    def encoded(self, batch: list[Episode]) -> list[Episode]:
        for key, encoder in self.encoders.items():
            path, block_stats = encoder.finish()
            offset = 0
            for ep, ep_stats in zip(batch, block_stats):
                ep.videos[key] = video.VideoSegment(path, offset / self.fps, (offset + len(ep)) / self.fps, ep_stats)
                offset += len(ep)
        return batch


def _holds_episodes(root: Path) -> bool:
    try:
        return paths.read_json(root / layout.INFO)["total_episodes"] > 0
    except (DatasetError, KeyError, TypeError):
        return False


def _collect(config: CollectConfig, method: Method, task, operator, root: Path,
             progress: Callable[[Episode, int], None] | None, created: list[bool]) -> CollectSummary:
    """``collect`` once the options are checked; appends to ``created`` once it has created the dataset."""
    takeover = config.takeover_config()
    width, height = config.camera_size
    new = not (root / layout.INFO).exists()
    with (open_for_collection(root, task, method, {name: (height, width) for name in config.cameras},
                              config.camera_codec) as ds,
          video.scratch_folder() if config.cameras else contextlib.nullcontext() as scratch):
        if new:
            created.append(True)
        drivers = _driving_systems(ds, config.iteration, task) if takeover else ()
        codec = config.camera_codec or ds.camera_codec or video.DEFAULT_CODEC
        sigma = sigma_for_iteration(ds, config.iteration, method)
        disturbance = Disturbance(sigma if method.disturbance else None, len(task.action_names))
        commit_each = operator.commits_each_episode
        already = sum(1 for e in ds.episodes_meta if e["iteration"] == config.iteration)
        env = task.make_env()
        pending: list[Episode] = []
        frames = successes = manual = committed = operator_steps = 0
        started = last_commit = time.perf_counter()
        streams = None
        try:
            if config.cameras:
                streams = CameraStreams(ds.video_keys, ds.fps, Path(scratch), codec)
            operator.attach(env, iteration=config.iteration, sigma=np.asarray(sigma))
            j = already
            while j < already + config.episodes:
                env_seed, rng = episode_seed(config.seed, "collect", config.iteration, j)
                if takeover:
                    system = drivers[j % len(drivers)]
                    ep = run_takeover_episode(task, env, system, operator, takeover, seed=env_seed,
                                              disturbance=disturbance, rng=rng, iteration=config.iteration,
                                              system_label=system.directory.relative_to(ds.root).as_posix(),
                                              cameras=config.cameras, camera_size=config.camera_size)
                    operator_steps += int(ep.intervention.sum())
                else:
                    ep = run_operator_episode(task, env, operator, seed=env_seed, disturbance=disturbance,
                                              rng=rng, iteration=config.iteration, cameras=config.cameras,
                                              camera_size=config.camera_size)
                if operator.discarded():  # redone from the same seed, so the same scene
                    if operator.stopped():
                        break
                    continue
                j += 1
                if streams:
                    streams.add(ep)
                pending.append(ep)
                frames += len(ep)
                successes += ep.success
                manual += ep.manual_steps(task.manual_modes)
                if commit_each or time.perf_counter() - last_commit >= config.commit_every_s:
                    batch, pending = pending, []
                    ds.append_episodes(streams.encoded(batch) if streams else batch)
                    committed += len(batch)
                    last_commit = time.perf_counter()
                if progress:
                    progress(ep, committed)
                if operator.stopped():
                    break
        finally:
            try:
                if pending:
                    batch, pending = pending, []
                    ds.append_episodes(streams.encoded(batch) if streams else batch)
            finally:  # however the last commit ends
                operator.close()
                env.close()
                if streams:
                    streams.close()
        ds.compact()
        return CollectSummary(dataset=ds.root, iteration=config.iteration, episodes=j - already,
                              frames=frames, successes=successes, manual_steps=manual,
                              sigma=np.asarray(sigma).tolist(), seconds=time.perf_counter() - started,
                              operator={"kind": operator.kind, "id": operator.id},
                              takeover_steps=operator_steps if takeover else None)


def _driving_systems(ds: DipaDataset, iteration: int, task) -> tuple:
    """The learned systems of iteration k - 1's checkpoint set, which drive iteration k's
    takeover episodes in turn (episode j: seed j mod the set's size, in seed order)."""
    from dipa_cli.learning.checkpoints import load_set, set_seeds

    if not set_seeds(ds.root, iteration - 1):
        raise DipaError(f"iteration {iteration} is collected by takeover, driven by the policies of iteration "
                        f"{iteration - 1}; run `dipa train --dataset {ds.root} --iter {iteration - 1}` first")
    return load_set(ds.root, iteration - 1, task).systems
