"""A dataset's metadata: the layout a new one is made with (``DatasetSpec``, the features),
``meta/info.json`` and ``meta/dipa.json`` loaded and checked (``load_metadata``), and the
accessors every reader and writer uses (``DatasetMetadata``: modes, names, counts, cameras,
the Σ history, the task string). Nothing here reads or writes frames.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dipa_cli import limits
from dipa_cli.dataset import layout, paths, rules, sidecar, stats, video
from dipa_cli.dataset.io_utils import read_parquet
from dipa_cli.errors import DatasetError


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


@dataclass(frozen=True)
class DatasetSpec:
    """What a new dataset is for: the task, its mode table and the vector layouts."""

    task_name: str
    task_config: dict[str, Any]
    modes: list[dict[str, Any]]
    cycle: list[int]
    state_names: list[str]
    action_names: list[str]
    fps: int
    method: str | None = None
    takeover: bool = False
    """The dataset records who acted and the operator's intent (``layout.TAKEOVER_FEATURES``)."""
    environment_state_names: list[str] = field(default_factory=list)
    """The state names (in ``state_names`` order) stored as ``observation.environment_state``."""
    robot_type: str | None = None
    """LeRobot's ``robot_type`` in ``meta/info.json``: the robot that acts (``Task.robot_type``)."""

    @classmethod
    def from_task(cls, task, method: str | None = None, takeover: bool = False) -> "DatasetSpec":
        return cls(task_name=task.name, task_config=task.config, modes=[m.to_dict() for m in task.modes],
                   cycle=list(task.cycle), state_names=list(task.state_names),
                   action_names=list(task.action_names), fps=int(task.fps), method=method,
                   environment_state_names=list(task.environment_state_names), takeover=takeover,
                   robot_type=task.robot_type)


def with_cameras(features: dict[str, dict], cameras: dict[str, tuple[int, int]]) -> dict[str, dict]:
    """``features`` with a video feature per camera (name → (height, width)) after dipa's own and
    before LeRobot's default ones, where ``LeRobotDatasetMetadata.create`` puts a recording's."""
    own = {k: f for k, f in features.items() if k not in layout.LEROBOT_DEFAULT_FEATURES}
    defaults = {k: f for k, f in features.items() if k in layout.LEROBOT_DEFAULT_FEATURES}
    return own | {layout.video_key(name): video.feature(h, w) for name, (h, w) in cameras.items()} | defaults


class DatasetMetadata:
    """``meta/info.json`` (``info``) and ``meta/dipa.json`` (``meta``) of the dataset at ``root``,
    with accessors. A writer replaces ``info`` and ``meta`` with each commit."""

    def __init__(self, root: Path, info: dict, meta: dict):
        self.root = root
        self.info = info
        self.meta = meta

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def task_name(self) -> str:
        return self.meta["task"]["name"]

    @property
    def task_config(self) -> dict:
        """As recorded, with the options an older recording leaves out filled in
        (``tasks.registry.stored_config``)."""
        from dipa_cli.tasks.registry import stored_config

        return stored_config(self.task_name, self.meta["task"]["config"])

    @property
    def method(self) -> str | None:
        return self.meta["method"]

    @property
    def modes(self) -> list[dict]:
        return self.meta["modes"]

    @property
    def manual_modes(self) -> list[int]:
        return [m["id"] for m in self.modes if m["manual"]]

    @property
    def cycle(self) -> list[int]:
        return self.meta["cycle"]

    @property
    def state_names(self) -> list[str]:
        return self.meta["state_names"]

    @property
    def environment_state_names(self) -> list[str]:
        return self.meta["environment_state_names"]

    @property
    def action_names(self) -> list[str]:
        return self.meta["action_names"]

    @property
    def has_takeover(self) -> bool:
        """Whether the dataset records who acted and the operator's intent on every step."""
        return layout.INTERVENTION in self.info["features"]

    @property
    def spec(self) -> DatasetSpec:
        return DatasetSpec(task_name=self.task_name, task_config=self.task_config, modes=self.modes,
                           cycle=self.cycle, state_names=self.state_names, action_names=self.action_names,
                           fps=self.fps, method=self.method, takeover=self.has_takeover,
                           environment_state_names=self.environment_state_names, robot_type=self.robot_type)

    @property
    def robot_type(self) -> str | None:
        """LeRobot's ``robot_type`` (``meta/info.json``), None where it records none."""
        value = self.info.get("robot_type")
        return value if isinstance(value, str) else None

    @property
    def video_keys(self) -> list[str]:
        """Feature keys of the camera streams (``observation.images.<camera>``), in info.json's order."""
        return [k for k, f in self.info["features"].items() if isinstance(f, dict) and f.get("dtype") == "video"]

    def camera_shape(self, key: str) -> tuple[int, int, int]:
        return tuple(self.info["features"][key]["shape"])

    @property
    def camera_codec(self) -> str | None:
        """The encoder of the camera streams (``video.CODECS``), None before the first is written."""
        features = self.info["features"]
        return next((codec for key in self.video_keys if (codec := video.codec_of(features[key]))), None)

    @property
    def num_episodes(self) -> int:
        return int(self.info["total_episodes"])

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def episodes_meta(self) -> list[dict]:
        return self.meta["episodes"]

    @property
    def sigma_history(self) -> list[dict]:
        return self.meta["sigma_history"]

    @property
    def iterations(self) -> list[int]:
        """Iterations that have at least one episode, ascending."""
        return sorted({e["iteration"] for e in self.episodes_meta})

    def sigma(self, iteration: int) -> np.ndarray | None:
        """Σ_k for collecting iteration k, or None when it has not been estimated yet."""
        for entry in self.sigma_history:
            if entry["iteration"] == iteration:
                return np.asarray(entry["sigma"], np.float64)
        return None

    @property
    def workload(self) -> list[dict]:
        """The NASA-TLX ratings recorded after collections (``operators/tlx.py``), oldest first."""
        return self.meta.get("workload", [])

    def task_string(self) -> str:
        """LeRobot's task string (``meta/tasks.parquet``)."""
        if getattr(self, "_task_str", None) is None:
            column = read_parquet(self.root / layout.TASKS, columns=["task"]).column("task")
            if len(column) == 0 or not pa.types.is_string(column.type):
                raise DatasetError(f"{self.root / layout.TASKS} holds no task string; run `dipa dataset validate`")
            self._task_str = column[0].as_py()
        return self._task_str

    def load_stats(self) -> dict | None:
        """``meta/stats.json`` as numpy arrays, None before the first episode."""
        path = self.root / layout.STATS
        if not path.exists():
            return None
        try:
            return stats.from_json(paths.read_json(path))
        except ValueError as err:
            raise DatasetError(f"{path} is not LeRobot feature statistics ({err}); "
                               f"run `dipa dataset validate --dataset {self.root}`") from None


def load_metadata(root: Path) -> tuple[dict, dict]:
    """``meta/info.json`` and ``meta/dipa.json``, checked to be what every accessor assumes."""
    info = paths.read_json(root / layout.INFO)
    meta = sidecar.load_sidecar(root)
    naming = (rules.environment_names_problems(meta["state_names"], meta["environment_state_names"])
              + rules.mode_table_problems(meta["modes"], meta["cycle"]))
    if naming:
        raise DatasetError(f"{root / layout.SIDECAR}: {naming[0]}; run `dipa dataset validate --dataset {root}`")
    problems = info_problems(info, meta)
    if problems:
        raise DatasetError(f"{root / layout.INFO}: {problems[0]}; run `dipa dataset validate --dataset {root}`")
    return info, meta


def info_problems(info: dict, meta: dict) -> list[str]:
    """What in ``info.json`` does not fit a dipa dataset described by ``meta`` (types, bounds,
    the vector widths and the episode count)."""
    def count(key: str) -> bool:
        value = info.get(key)
        return type(value) is int and 0 <= value <= limits.MAX_COUNT

    problems = []
    fps = info.get("fps")
    if type(fps) is not int or not 1 <= fps <= limits.MAX_FPS:
        problems.append(f"fps is {fps!r}, expected a whole number from 1 to {limits.MAX_FPS}")
    problems += [f"{key} is {info.get(key)!r}, expected a whole number from 0 to {limits.MAX_COUNT}"
                 for key in ("total_episodes", "total_frames") if not count(key)]
    features = info["features"]
    robot, environment = layout.state_split(meta["state_names"], meta["environment_state_names"])
    widths = {layout.STATE: len(robot), layout.ACTION: len(meta["action_names"]),
              layout.DISTURBANCE: len(meta["action_names"]), layout.MODE: 1, layout.ITERATION: 1}
    if len(environment):
        widths[layout.ENVIRONMENT_STATE] = len(environment)
    for key, width in widths.items():
        feature = features.get(key)
        if not isinstance(feature, dict) or feature.get("shape") != [width]:
            shape = feature.get("shape") if isinstance(feature, dict) else feature
            problems.append(f"feature {key} has shape {shape!r}, expected [{width}] (from meta/dipa.json)")
    problems += _video_feature_problems(features) + template_problems(info)
    if not problems and info["total_episodes"] != len(meta["episodes"]):
        problems.append(f"total_episodes is {info['total_episodes']} but meta/dipa.json lists "
                        f"{len(meta['episodes'])} episodes")
    return problems


def _video_feature_problems(features: dict) -> list[str]:
    """A video feature must be ``observation.images.<camera>`` of RGB frames of a size dipa writes."""
    problems = []
    for key, feature in features.items():
        if not (isinstance(feature, dict) and feature.get("dtype") == "video"):
            continue
        shape = feature.get("shape")
        if layout.camera_of(key) is None:
            problems.append(f"video feature {key!r} is not observation.images.<camera> (a camera name of letters, "
                            f"digits, '_' and '-')")
        elif not (isinstance(shape, list) and len(shape) == 3 and all(type(v) is int for v in shape)
                  and shape[2] == 3 and limits.MIN_CAMERA_SIDE <= shape[0] <= limits.MAX_CAMERA_HEIGHT
                  and limits.MIN_CAMERA_SIDE <= shape[1] <= limits.MAX_CAMERA_WIDTH):
            problems.append(f"video feature {key} has shape {shape!r}, expected [height, width, 3] within "
                            f"{limits.MAX_CAMERA_WIDTH}×{limits.MAX_CAMERA_HEIGHT}")
    return problems


def template_problems(info: dict) -> list[str]:
    """``data_path`` and ``video_path`` must be LeRobot's default templates: LeRobot's readers
    fill them in, so any other template could name a file anywhere."""
    problems = []
    if info.get("data_path") != layout.DATA_PATH:
        problems.append(f"data_path is {info.get('data_path')!r}, expected LeRobot's {layout.DATA_PATH!r}")
    features = info.get("features")
    videos = isinstance(features, dict) and any(isinstance(f, dict) and f.get("dtype") == "video"
                                                for f in features.values())
    if info.get("video_path") != layout.VIDEO_PATH and (videos or info.get("video_path") is not None):
        problems.append(f"video_path is {info.get('video_path')!r}, expected LeRobot's {layout.VIDEO_PATH!r}"
                        f"{'' if videos else ' or null'}")
    return problems


def check_is_dipa_dataset(root: Path) -> None:
    """Raise a one-line ``DatasetError`` saying what ``root`` is when it is not a dipa dataset."""
    if not root.exists():
        raise DatasetError(f"{root} does not exist")
    if not root.is_dir():
        raise DatasetError(f"{root} is not a folder")
    # what the folder is before walking it: `--dataset /` must be refused at once
    paths.check_no_links(root, layout.INFO, "the dataset")
    info_path = root / layout.INFO
    if not info_path.exists():
        if (root / layout.LOCK).is_file() and not paths.links_under(root / "meta"):
            raise DatasetError(f"{root} holds a dataset whose creation was interrupted (no meta/info.json yet); "
                               f"run the command that creates it again, or remove the folder")
        if (root / "meta" / "info.json").exists() or (root / "meta").exists():
            raise DatasetError(f"{root} has no meta/info.json: not a LeRobot dataset")
        raise DatasetError(f"{root} is not a dataset (no meta/info.json)")
    info = paths.read_json(info_path)
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version != layout.CODEBASE_VERSION:
        raise DatasetError(f"{root} is a LeRobot {version or 'unknown-version'} dataset; dipa reads "
                           f"{layout.CODEBASE_VERSION} (convert it with lerobot's v30 converter first)")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(f"{info_path} has no features table")
    missing = [k for k in (layout.MODE, layout.ITERATION, layout.DISTURBANCE) if k not in features]
    if missing or not (root / layout.SIDECAR).exists():
        what = f"no {', '.join(missing)} feature{'s' if len(missing) > 1 else ''}" if missing else "no meta/dipa.json"
        raise DatasetError(f"{root} is a plain LeRobot dataset ({what}); "
                           f"bring it in with `dipa dataset import-lerobot {root} --out DIR`")
    paths.check_no_links_under(root)


def missing_task_advice(ds: DatasetMetadata) -> str | None:
    """For a dataset imported without a task (``convert.import_lerobot``: its configuration names
    its ``source`` and ``labelling``): what to run so that the loop can train on it; None for any
    other dataset."""
    source = ds.task_config.get("source") if isinstance(ds.task_config, dict) else None
    if not isinstance(source, str) or "labelling" not in ds.task_config:
        return None
    quoted = shlex.quote(source)
    return (f"{ds.root} records no task (it was imported without one); import it again for a task: "
            f"`dipa dataset import-lerobot {quoted} --out DIR --task NAME` (or --task-file FILE), or label its "
            f"modes: `dipa dataset label-modes {quoted} --rules FILE --out DIR`")
