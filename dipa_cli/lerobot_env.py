"""dipa's tasks as a LeRobot env: ``lerobot-eval --env.type=dipa`` (the ``lerobot_env_dipa``
plugin distribution imports this module, which registers the configuration).

    lerobot-eval --policy.path=outputs/act/checkpoints/000005/pretrained_model \\
        --env.type=dipa --env.dataset=datasets/reach-bc --eval.n_episodes=10 --eval.batch_size=1

``--env.dataset`` rebuilds the task exactly as a dipa dataset recorded it (its stored
configuration); otherwise ``--env.task=NAME`` with ``--env.options='{objects: 1}'`` as
``dipa collect --task NAME --option ...`` takes them. The env is the task's own Gymnasium env
(``task.make_env``, the ids dipa registers), its flat state vector split as a dipa dataset
stores it: ``agent_pos`` (LeRobot's ``observation.state``) holds the robot's state,
``environment_state`` (``observation.environment_state``) the scene's, each in the dataset's
dimension order, and ``pixels/<camera>`` (``observation.images.<camera>``) the views of
``--env.cameras`` at ``--env.camera_width`` × ``--env.camera_height``, as ``dipa collect
--camera`` records them. ``info["is_success"]`` is the task's success.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

ROBOT_KEY = "agent_pos"
ENVIRONMENT_KEY = "environment_state"
PIXELS_KEY = "pixels"


def _task(config: "DipaEnv"):
    from dipa_cli.tasks import load_task, task_from_config

    if config.dataset:
        from dipa_cli.dataset import DipaDataset

        ds = DipaDataset.open(config.dataset)
        return task_from_config(ds.task_name, ds.task_config)
    if not config.task:
        raise ValueError("--env.type=dipa needs --env.task=NAME (a `dipa tasks` name) or --env.dataset=DIR")
    return load_task(config.task, **config.options)


class LeRobotObservation(gymnasium.Wrapper):
    """A dipa task's env with LeRobot's observation dict (see the module docstring)."""

    def __init__(self, task, env, cameras: tuple[str, ...], size: tuple[int, int]):
        super().__init__(env)
        self._robot = np.array([task.state_names.index(n) for n in task.robot_state_names], np.int64)
        self._environment = np.array([task.state_names.index(n) for n in task.environment_state_names], np.int64)
        self._cameras, self._size = cameras, size
        self._max_episode_steps = task.max_steps
        self.task = task.name
        self.task_description = task.config.get("title") or task.name
        spaces: dict[str, gymnasium.Space] = {ROBOT_KEY: _box(len(self._robot))}
        if len(self._environment):
            spaces[ENVIRONMENT_KEY] = _box(len(self._environment))
        if cameras:
            width, height = size
            spaces[PIXELS_KEY] = gymnasium.spaces.Dict(
                {name: gymnasium.spaces.Box(0, 255, (height, width, 3), np.uint8) for name in cameras})
        self.observation_space = gymnasium.spaces.Dict(spaces)

    def _observation(self, state: np.ndarray) -> dict[str, Any]:
        state = np.asarray(state, np.float32)
        out: dict[str, Any] = {ROBOT_KEY: state[self._robot]}
        if len(self._environment):
            out[ENVIRONMENT_KEY] = state[self._environment]
        if self._cameras:
            out[PIXELS_KEY] = self.env.unwrapped.render_cameras(self._cameras, *self._size)
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        state, info = self.env.reset(seed=seed)
        return self._observation(state), {"is_success": False, **info}

    def step(self, action):
        state, reward, terminated, truncated, info = self.env.step(np.asarray(action, np.float32))
        return self._observation(state), reward, terminated, truncated, {"is_success": bool(terminated), **info}


def _box(width: int) -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(-np.inf, np.inf, (width,), np.float32)


@EnvConfig.register_subclass("dipa")
@dataclass
class DipaEnv(EnvConfig):
    """A dipa task in ``lerobot-eval``; see the module docstring."""

    task: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    dataset: str | None = None
    cameras: list[str] = field(default_factory=list)
    camera_width: int = 128
    camera_height: int = 128
    render_mode: str | None = "rgb_array"
    """What ``lerobot-eval`` renders into its videos: the scene's overview camera (None: nothing)."""

    def __post_init__(self):
        task = _task(self)
        self.fps = task.fps
        unknown = [c for c in self.cameras if c not in task.cameras]
        if unknown:
            raise ValueError(f"task {task.name!r} has no camera {unknown[0]!r}; "
                             f"it has {', '.join(task.cameras) or 'none'}")
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(task.action_names),)),
                         ROBOT_KEY: PolicyFeature(type=FeatureType.STATE, shape=(len(task.robot_state_names),))}
        self.features_map = {ACTION: ACTION, ROBOT_KEY: OBS_STATE}
        if task.environment_state_names:
            self.features[ENVIRONMENT_KEY] = PolicyFeature(type=FeatureType.ENV,
                                                           shape=(len(task.environment_state_names),))
            self.features_map[ENVIRONMENT_KEY] = OBS_ENV_STATE
        for name in self.cameras:
            key = f"{PIXELS_KEY}/{name}"
            self.features[key] = PolicyFeature(type=FeatureType.VISUAL,
                                               shape=(self.camera_height, self.camera_width, 3))
            self.features_map[key] = f"{OBS_IMAGES}.{name}"

    @property
    def gym_kwargs(self) -> dict:
        return {"render_mode": self.render_mode}

    def make_one(self) -> gymnasium.Env:
        """One env of the task (what ``create_envs`` vectorises)."""
        task = _task(self)
        return LeRobotObservation(task, task.make_env(render_mode=self.render_mode), tuple(self.cameras),
                                  (self.camera_width, self.camera_height))

    def create_envs(self, n_envs: int,
                    use_async_envs: bool = False) -> dict[str, dict[int, gymnasium.vector.VectorEnv]]:
        from gymnasium.vector import AutoresetMode

        if use_async_envs and n_envs > 1:
            vector = gymnasium.vector.AsyncVectorEnv([self.make_one] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP,
                                                     context="forkserver")
        else:
            vector = gymnasium.vector.SyncVectorEnv([self.make_one] * n_envs, autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vector}}
