"""A policy trained by ``lerobot-train`` (ACT, Diffusion) on a dipa dataset, as a learned
system of dipa's rollouts.

Such a policy gives the full action at every step from what it was trained on, the robot's
state (``observation.state``), the scene's (``observation.environment_state``) and the camera
views it was trained with (``observation.images.<camera>``, rendered from the task's env at each
step at the policy's frame size, as ``dipa collect --camera`` recorded them): it has no
mode-switching policy, so it is evaluated as BC and DART are, on the task without partial
automation. Loading reads only the folder named, a ``pretrained_model`` folder that
lerobot-train writes: ``config.json``, ``model.safetensors`` and the two processor pipelines
(JSON, with their statistics in safetensors files beside them). Nothing is unpickled, and a
pipeline step must be one of LeRobot's registered steps a plain policy uses: a step naming a
Python class to import is refused before LeRobot sees it.
"""

from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dipa_cli.dataset import paths
from dipa_cli.errors import DipaError
from dipa_cli.learning.policy import Policy

SUPPORTED_TYPES = ("act", "diffusion")
"""Policy types run and tested on dipa data (``docs/lerobot.md``)."""
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
PIPELINE_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
TRAIN_CONFIG_FILE = "train_config.json"
PIPELINE_STEPS = frozenset({"rename_observations_processor", "to_batch_processor", "device_processor",
                            "normalizer_processor", "unnormalizer_processor"})
"""The registered processor steps of ACT's and Diffusion's pipelines."""
MAX_JSON_BYTES = 1 << 20
MAX_MODEL_BYTES = 8 << 30
STATE_KEY = "observation.state"
ENVIRONMENT_KEY = "observation.environment_state"
IMAGES_PREFIX = "observation.images."
ACTION_KEY = "action"


def _refuse(directory: Path, why: str) -> DipaError:
    return DipaError(f"{directory} is not a LeRobot policy dipa can run: {why}")


def _regular_file(directory: Path, name: str) -> Path:
    path = directory / paths.check_name(name, f"{directory}: file")
    if path.is_symlink() or not path.is_file():
        raise _refuse(directory, f"{name} is missing or not a regular file (lerobot-train writes it in "
                                 f"checkpoints/<step>/pretrained_model)")
    return path


def _feature_shape(features, key: str):
    feature = features.get(key) if isinstance(features, dict) else None
    return feature.get("shape") if isinstance(feature, dict) else None


def check_folder(directory: Path, task) -> dict:
    """The policy's ``config.json`` after checking the folder and its files: no links, the
    files lerobot-train writes, a supported type whose inputs and output are the task's
    robot state, environment state and action widths, processor steps of ``PIPELINE_STEPS``
    with their statistics files in the folder."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DipaError(f"{directory} is not a folder" if directory.exists() else f"{directory} does not exist")
    links = paths.links_under(directory)
    if links or directory.is_symlink():
        raise _refuse(directory, f"{(links or [directory])[0]} is a symbolic link")
    config = paths.read_json(_regular_file(directory, CONFIG_FILE), MAX_JSON_BYTES)
    if not isinstance(config, dict) or config.get("type") not in SUPPORTED_TYPES:
        kind = config.get("type") if isinstance(config, dict) else None
        raise _refuse(directory, f"its type is {kind!r}; dipa runs {', '.join(SUPPORTED_TYPES)}")
    robot, environment = len(task.robot_state_names), len(task.environment_state_names)
    inputs = config.get("input_features")
    want = {STATE_KEY: [robot], **({ENVIRONMENT_KEY: [environment]} if environment else {})}
    vectors = {k: v for k, v in inputs.items() if not k.startswith(IMAGES_PREFIX)} if isinstance(inputs, dict) else None
    if vectors is None or set(vectors) != set(want) or any(_feature_shape(inputs, k) != shape
                                                          for k, shape in want.items()):
        have = {k: _feature_shape(inputs, k) for k in vectors} if vectors is not None else inputs
        raise _refuse(directory, f"its inputs are {have}; task {task.name} has {want} (robot state, "
                                 f"environment state)")
    camera_inputs(directory, inputs, task)
    outputs = config.get("output_features")
    if not isinstance(outputs, dict) or set(outputs) != {ACTION_KEY} or _feature_shape(outputs, ACTION_KEY) != [
            len(task.action_names)]:
        raise _refuse(directory, f"its output is not one action of {len(task.action_names)} dimensions")
    for name in PIPELINE_FILES:
        pipeline = paths.read_json(_regular_file(directory, name), MAX_JSON_BYTES)
        steps = pipeline.get("steps") if isinstance(pipeline, dict) else None
        if not isinstance(steps, list):
            raise _refuse(directory, f"{name} has no list of steps")
        for step in steps:
            if not isinstance(step, dict) or "class" in step or step.get("registry_name") not in PIPELINE_STEPS:
                shown = step.get("registry_name", step.get("class")) if isinstance(step, dict) else step
                raise _refuse(directory, f"{name} has the step {str(shown)[:80]!r}; dipa loads only "
                                         f"{', '.join(sorted(PIPELINE_STEPS))}")
            if "state_file" in step:
                state_file = step["state_file"]
                if not (isinstance(state_file, str) and state_file.endswith(".safetensors")):
                    raise _refuse(directory, f"{name} names the statistics file {str(state_file)[:80]!r}")
                _regular_file(directory, state_file)
    model = _regular_file(directory, MODEL_FILE)
    if model.stat().st_size > MAX_MODEL_BYTES:
        raise _refuse(directory, f"{MODEL_FILE} is larger than the {MAX_MODEL_BYTES} bytes dipa loads")
    return config


def camera_inputs(directory: Path, inputs: dict, task) -> dict[str, tuple[int, int]]:
    """Camera name → (height, width) of the policy's image inputs, each a view of ``task``
    at a frame size its env renders."""
    from dipa_cli.dataset import video
    from dipa_cli.errors import DatasetError

    cameras = {}
    for key in inputs:
        if not key.startswith(IMAGES_PREFIX):
            continue
        name, shape = key[len(IMAGES_PREFIX):], _feature_shape(inputs, key)
        if name not in task.cameras:
            raise _refuse(directory, f"it sees camera {name[:80]!r}; task {task.name} renders "
                                     f"{', '.join(task.cameras) or 'no camera'}")
        if not (isinstance(shape, list) and len(shape) == 3 and shape[0] == 3):
            raise _refuse(directory, f"its camera {name} has shape {shape!r}, not [3, height, width]")
        try:
            video.check_frame_size(shape[2], shape[1])
        except DatasetError as err:
            raise _refuse(directory, str(err)) from None
        cameras[name] = (shape[1], shape[2])
    return cameras


def _training_seed(directory: Path) -> int:
    """The seed lerobot-train recorded (``train_config.json``), 0 when it recorded none."""
    path = directory / TRAIN_CONFIG_FILE
    if not path.is_file() or path.is_symlink():
        return 0
    seed = paths.read_json(path, MAX_JSON_BYTES)
    seed = seed.get("seed") if isinstance(seed, dict) else None
    return seed if type(seed) is int and seed >= 0 else 0


class LeRobotPolicy(Policy):
    """A policy trained by lerobot-train as a learned system without partial automation:
    ``manual_action`` for every step, ``reset`` at the start of each episode, one episode at a
    time (it remembers its earlier steps)."""

    partial_automation = False

    def __init__(self, directory: Path, task, policy, preprocessor, postprocessor, policy_type: str, seed: int,
                 cameras: dict[str, tuple[int, int]] | None = None):
        self.directory = directory
        self.policy_type = policy_type
        self.seed = seed
        self.cameras = dict(cameras or {})
        """Camera name → (height, width) of the views the policy sees."""
        self._env = None
        self._policy, self._pre, self._post = policy, preprocessor, postprocessor
        self._robot = np.array([task.state_names.index(n) for n in task.robot_state_names], np.int64)
        self._environment = np.array([task.state_names.index(n) for n in task.environment_state_names], np.int64)
        self._task_string = task.name

    @classmethod
    def load(cls, directory: str | Path, task) -> "LeRobotPolicy":
        """The policy in ``directory`` (see ``check_folder``), on the CPU, in evaluation mode."""
        directory = Path(directory)
        config = check_folder(directory, task)
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        cpu = {"device_processor": {"device": "cpu"}}
        try:
            with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints where it loads from
                policy_config = PreTrainedConfig.from_pretrained(str(directory), local_files_only=True)
                policy_config.device = "cpu"
                policy = get_policy_class(config["type"]).from_pretrained(str(directory), config=policy_config,
                                                                          local_files_only=True)
                pre, post = make_pre_post_processors(policy_config, pretrained_path=str(directory),
                                                     preprocessor_overrides=cpu, postprocessor_overrides=cpu)
        except Exception as err:  # noqa: BLE001 - LeRobot's parsers raise many kinds; each means "cannot load"
            detail = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
            raise _refuse(directory, detail) from None
        return cls(directory, task, policy, pre, post, config["type"], _training_seed(directory),
                   camera_inputs(directory, config["input_features"], task))

    def watch(self, env) -> None:
        """The env whose camera views the policy sees at each step (``cameras``)."""
        self._env = env.unwrapped

    def reset(self, seed: int) -> None:
        """Forget the previous episode (ACT's action queue, Diffusion's observation queue) and
        seed torch, so that a Diffusion policy's sampling repeats with the episode."""
        import torch

        torch.manual_seed(seed)
        self._policy.reset()

    def decide_mode(self, state: np.ndarray, current_mode: int, constrained: bool = True) -> int:
        return current_mode  # one manual mode

    def manual_action(self, state: np.ndarray, mode: int) -> np.ndarray:
        import torch

        state = np.asarray(state, np.float32)
        observation = {STATE_KEY: torch.from_numpy(state[self._robot])}
        if len(self._environment):
            observation[ENVIRONMENT_KEY] = torch.from_numpy(state[self._environment])
        for name, (height, width) in self.cameras.items():  # as LeRobotDataset gives frames: CHW in [0, 1]
            if self._env is None:
                raise DipaError(f"{self.directory}: the policy sees camera {name}; give it the env (watch)")
            frame = self._env.render_cameras((name,), width, height)[name]
            observation[IMAGES_PREFIX + name] = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
        with torch.inference_mode():
            batch = self._pre({**observation, "task": self._task_string})
            action = self._post(self._policy.select_action(batch))
        return action.reshape(-1).numpy().astype(np.float32)


@dataclass
class LeRobotSet:
    """One LeRobot policy in the place of a checkpoint set (``systems``, ``provenance``)."""

    policy: Any
    iteration: int
    """The dataset's last iteration: lerobot-train reads every episode of the dataset."""
    modes: list[dict]
    """The mode table of the task it is evaluated on (one manual mode)."""

    @classmethod
    def load(cls, directory: Path, task, ds) -> "LeRobotSet":
        if task.partial_automation:
            raise DipaError(f"task {task.name} has automatic modes with this configuration; a LeRobot policy "
                            f"gives every action and is evaluated without partial automation")
        return cls(LeRobotPolicy.load(directory, task), max(ds.iterations, default=1), task.mode_table()["modes"])

    @property
    def systems(self) -> list:
        return [self.policy]

    @property
    def policy_type(self) -> str:
        return self.policy.policy_type

    @property
    def method(self) -> str:
        """What the metrics and the report call it: ``lerobot-act``, ``lerobot-diffusion``."""
        return f"lerobot-{self.policy_type}"

    def provenance(self, root: Path) -> dict:
        from dipa_cli.dataset.manifest import file_entry

        directory = Path(self.policy.directory)
        return {"lerobot_policy": {"path": str(directory.resolve()), "type": self.policy.policy_type,
                                   "training_seed": self.policy.seed,
                                   "model_sha256": file_entry(directory / "model.safetensors")["sha256"]},
                "modes": self.modes}
