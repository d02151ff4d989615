"""Write a trained system of a dataset as a LeRobot policy folder (``--policy.path=DIR``).

The folder holds what LeRobot's ``save_pretrained`` writes for any policy: ``config.json``
(type ``dipa``: the system's ``system.json``, the task configuration, the observation layout),
``model.safetensors`` (the networks' weights, bit for bit dipa's) and the two processor
pipelines. On a dipa task the observation is a dipa dataset's (``observation.state``, the
robot's state, and ``observation.environment_state``, the scene's) and the action dipa's; on a
LeRobot robot (task ``lerobot_robot``) the observation is what ``lerobot-rollout`` gives a
policy (the robot's ``.pos``/``.vel`` numbers, in its order) and the action the robot's targets.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from dipa_cli.errors import DipaError
from dipa_cli.learning.checkpoints import load_set
from dipa_cli.learning.lerobot_dipa.configuration_dipa import DipaConfig
from dipa_cli.learning.lerobot_dipa.modeling_dipa import DipaPolicy
from dipa_cli.learning.lerobot_dipa.processor_dipa import make_dipa_pre_post_processors

ROBOT_TASK = "lerobot_robot"


def _rollout_features(features: dict) -> list[str]:
    """The names ``lerobot-rollout`` routes to a policy, in the robot's order (numbers named ``.pos`` or ``.vel``)."""
    return [k for k, v in features.items() if v is float and k.endswith((".pos", ".vel"))]


def _robot_layout(task) -> tuple[dict[str, list[str]], list[str]]:
    from lerobot.robots import make_robot_from_config

    from dipa_cli.tasks.lerobot_robot import lerobot_config

    robot = make_robot_from_config(lerobot_config("robot", task.config["robot"]))
    observed = _rollout_features(robot.observation_features)
    targets = [k for k in robot.action_features if k.endswith((".pos", ".vel"))]
    missing = [n for n in (*task.state_names, *targets) if n not in observed]
    if missing:
        raise DipaError(f"robot {robot.name}: lerobot-rollout would not give the policy {missing[0]!r} (it gives "
                        f"a robot's numbers named .pos or .vel: {', '.join(observed)})")
    unknown = [n for n in task.action_names if n not in targets]
    if unknown:
        raise DipaError(f"robot {robot.name} takes no action {unknown[0]!r}")
    return {OBS_STATE: observed}, targets


def policy_config(system, task, *, constrained: bool = True) -> DipaConfig:
    """The ``dipa`` policy configuration of ``system`` (a ``LearnedSystem``) on ``task``."""
    if task.name == ROBOT_TASK:
        layout, actions = _robot_layout(task)
    else:
        layout = {OBS_STATE: list(task.robot_state_names)}
        if task.environment_state_names:
            layout[OBS_ENV_STATE] = list(task.environment_state_names)
        actions = list(task.action_names)
    inputs = {key: PolicyFeature(type=FeatureType.ENV if key == OBS_ENV_STATE else FeatureType.STATE,
                                 shape=(len(names),)) for key, names in layout.items()}
    return DipaConfig(system=system.meta, task_name=task.name, task_config=task.config, state_layout=layout,
                      action_feature_names=actions, robot_targets=task.name == ROBOT_TASK, constrained=constrained,
                      input_features=inputs, output_features={ACTION: PolicyFeature(type=FeatureType.ACTION,
                                                                                     shape=(len(actions),))},
                      device="cpu", push_to_hub=False)


def policy_of(system, task, *, constrained: bool = True) -> DipaPolicy:
    """The ``dipa`` LeRobot policy holding ``system``'s networks."""
    policy = DipaPolicy(policy_config(system, task, constrained=constrained))
    weights = {}
    for name, network in system.networks.items():
        for i, (w, b) in enumerate(zip(network.weights, network.biases)):
            weights[f"networks.{name}.linears.{i}.weight"] = torch.from_numpy(w.T.copy())
            weights[f"networks.{name}.linears.{i}.bias"] = torch.from_numpy(b.copy())
    policy.load_state_dict(weights, strict=True)
    return policy


def export_policy(dataset: Path, iteration: int, out: Path, *, seed: int | None = None,
                  constrained: bool = True) -> Path:
    """Write the system of ``seed`` (default: the set's first) of iteration ``iteration`` of
    ``dataset`` as a LeRobot policy folder ``out``, which must not exist yet; written whole or not at all."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.tasks import task_from_config

    dataset, out = Path(dataset), Path(out)
    if os.path.lexists(out):
        raise DipaError(f"{out} exists; export-policy writes a new folder")
    ds = DipaDataset.open(dataset)
    task = task_from_config(ds.task_name, ds.task_config)
    checkpoints = load_set(dataset, iteration, task)
    systems = {s.seed: s for s in checkpoints.systems}
    chosen = checkpoints.seeds[0] if seed is None else seed
    if chosen not in systems:
        raise DipaError(f"iteration {iteration} of {dataset} has no seed {chosen}; its seeds are {checkpoints.seeds}")
    policy = policy_of(systems[chosen], task, constrained=constrained)
    preprocessor, postprocessor = make_dipa_pre_post_processors(policy.config)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        policy.save_pretrained(staging)
        preprocessor.save_pretrained(staging)
        postprocessor.save_pretrained(staging)
        os.rename(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out
