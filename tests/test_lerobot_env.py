"""dipa's tasks in ``lerobot-eval`` through the ``lerobot_env_dipa`` plugin: the env's
observation is what a dipa dataset stores, so a policy ``lerobot-train`` trained on dipa data
runs on it as LeRobot runs its own envs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.tasks import task_from_config

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "sample"
LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")


def test_the_env_features_are_the_dataset_features():
    from dipa_cli.lerobot_env import DipaEnv

    config = DipaEnv(dataset=str(SAMPLE))
    info = json.loads((SAMPLE / "meta" / "info.json").read_text())["features"]
    for key, lerobot_key in config.features_map.items():
        if key in config.features:
            assert list(config.features[key].shape) == info[lerobot_key]["shape"], key
    assert set(config.features_map.values()) == {"action", "observation.state", "observation.environment_state"}
    ds = DipaDataset.open(SAMPLE)
    task = task_from_config(ds.task_name, ds.task_config)
    assert config.fps == ds.info["fps"]

    env = config.make_one()
    observation, _ = env.reset(seed=3)
    state, _ = env.env.reset(seed=3)  # the task's own env, reset alike
    for key, lerobot_key in (("agent_pos", "observation.state"),
                             ("environment_state", "observation.environment_state")):
        names = info[lerobot_key]["names"]
        np.testing.assert_array_equal(observation[key], state[[task.state_names.index(n) for n in names]])
    observation, _, terminated, _, info_step = env.step(np.zeros(env.action_space.shape, np.float32))
    assert info_step["is_success"] == terminated
    env.close()


def test_camera_views_are_lerobot_image_features():
    from dipa_cli.lerobot_env import DipaEnv

    config = DipaEnv(task="reach", cameras=["overview"], camera_width=32, camera_height=24, render_mode=None)
    assert config.features_map["pixels/overview"] == "observation.images.overview"
    assert config.features["pixels/overview"].shape == (24, 32, 3)
    env = config.make_one()
    observation, _ = env.reset(seed=0)
    overview = observation["pixels"]["overview"]
    assert overview.shape == (24, 32, 3) and overview.dtype == np.uint8
    env.close()
    with pytest.raises(ValueError, match="no camera 'wrist'"):
        DipaEnv(task="reach", cameras=["wrist"])


@pytest.mark.slow
def test_lerobot_eval_runs_act_trained_by_lerobot_train_on_a_dipa_task(tmp_path, lerobot_plugins):
    pytest.importorskip("accelerate")
    from test_lerobot_policies import TINY_ACT, lerobot_train

    dataset = tmp_path / "reach"
    result = CliRunner().invoke(cli, ["collect", "--task", "reach", "--method", "bc", "--iter", "1",
                                      "--episodes", "3", "--dataset", str(dataset)])
    assert result.exit_code == 0, result.output
    model = lerobot_train(dataset, tmp_path / "act", TINY_ACT)
    out = tmp_path / "eval"
    done = subprocess.run([LEROBOT_EVAL, f"--policy.path={model}", "--policy.device=cpu", "--env.type=dipa",
                           f"--env.dataset={dataset}", "--eval.n_episodes=2", "--eval.batch_size=1",
                           f"--output_dir={out}"], capture_output=True, text=True, env=lerobot_plugins,
                          timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2
    assert all(Path(p).stat().st_size > 0 for p in overall["video_paths"])


@pytest.mark.slow
def test_lerobot_eval_renders_the_camera_an_act_policy_was_trained_with(tmp_path, lerobot_plugins):
    pytest.importorskip("accelerate")
    from test_lerobot_policies import TINY_ACT, lerobot_train

    dataset = tmp_path / "reach"
    result = CliRunner().invoke(cli, ["collect", "--task", "reach", "--method", "bc", "--iter", "1", "--episodes", "2",
                                      "--camera", "overview", "--camera-size", "64x48", "--dataset", str(dataset)])
    assert result.exit_code == 0, result.output
    model = lerobot_train(dataset, tmp_path / "act", [*TINY_ACT, "--policy.pretrained_backbone_weights=null"])
    out = tmp_path / "eval"
    command = [LEROBOT_EVAL, f"--policy.path={model}", "--policy.device=cpu", "--env.type=dipa",
               f"--env.dataset={dataset}", "--eval.n_episodes=1", "--eval.batch_size=1", "--env.render_mode=null",
               f"--output_dir={out}"]
    done = subprocess.run(command, capture_output=True, text=True, env=lerobot_plugins, timeout=900)
    assert done.returncode != 0 and "observation.images.overview" in done.stderr  # without the camera: refused
    done = subprocess.run([*command, "--env.cameras=[overview]", "--env.camera_width=64", "--env.camera_height=48"],
                          capture_output=True, text=True, env=lerobot_plugins, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
