"""The learned DIPA system as a LeRobot policy (type ``dipa``): ``dipa export-policy`` writes
the folder, LeRobot loads it as ``--policy.path`` does, and ``select_action`` gives the actions
dipa's own ``LearnedSystem`` gives, step for step, automatic modes and the mode cycle included."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.learning.checkpoints import load_set
from dipa_cli.tasks import load_task

LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")


def dipa(*args, code=0):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == code, result.output
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("dipa-policy")
    dataset = root / "reach"
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 8, "--dataset", dataset)
    dipa("train", "--dataset", dataset, "--iter", 1, "--seeds", 2, "--epochs", 60, "--patience", 60)
    return dataset


def load(folder: Path):
    """What ``--policy.path=folder`` does: the config by its type, then the policy class of that type."""
    import dipa_cli.learning.lerobot_dipa.configuration_dipa  # noqa: F401 - the plugin's registration
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    config = PreTrainedConfig.from_pretrained(folder)
    config.pretrained_path = folder
    return get_policy_class(config.type).from_pretrained(folder, config=config)


def observation(task, states: np.ndarray) -> dict:
    states = np.atleast_2d(states)
    robot = [task.state_names.index(n) for n in task.robot_state_names]
    environment = [task.state_names.index(n) for n in task.environment_state_names]
    return {"observation.state": torch.from_numpy(states[:, robot]),
            "observation.environment_state": torch.from_numpy(states[:, environment])}


def reference_episode(task, system, env, seed: int, constrained: bool = True):
    """One episode of dipa's learned system as ``dipa evaluate`` steps it: its states, modes, actions."""
    state, _ = env.reset(seed=seed)
    mode, rows = task.cycle[0], []
    for _ in range(task.max_steps):
        mode = system.decide_mode(state, mode, constrained)
        action = system.manual_action(state, mode) if task.is_manual(mode) else task.auto_action(mode, state)
        rows.append((state, mode, action))
        state, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return rows


@pytest.mark.parametrize("decoding", ["constrained", "free"])
def test_select_action_is_the_learned_systems_step_for_step(trained, tmp_path, decoding):
    task = load_task("reach")
    folder = tmp_path / "policy"
    dipa("export-policy", "--dataset", trained, "--iter", 1, "--seed", 1, "--out", folder, "--decoding", decoding)
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors",
                                                         "policy_postprocessor.json", "policy_preprocessor.json"]
    system = {s.seed: s for s in load_set(trained, 1, task).systems}[1]
    policy = load(folder)
    env = task.make_env()
    constrained = decoding == "constrained"
    seen_modes = set()
    for seed in range(4):
        policy.reset()  # the mode state starts again at the cycle's first mode
        for state, mode, action in reference_episode(task, system, env, 100 + seed, constrained):
            np.testing.assert_array_equal(policy.select_action(observation(task, state))[0].numpy(), action)
            assert int(policy._modes[0]) == mode
            seen_modes.add(mode)
    assert seen_modes == {m.id for m in task.modes}  # manual and automatic steps both compared
    env.close()


def test_each_row_of_a_batch_keeps_its_own_mode(trained, tmp_path):
    task = load_task("reach")
    folder = tmp_path / "policy"
    dipa("export-policy", "--dataset", trained, "--iter", 1, "--out", folder)
    system = load_set(trained, 1, task).systems[0]  # the default: the set's first seed
    policy = load(folder)
    envs = [task.make_env(), task.make_env()]
    episodes = [reference_episode(task, system, env, seed) for env, seed in zip(envs, (7, 8))]
    steps = min(len(e) for e in episodes)
    for t in range(steps):
        states = np.stack([e[t][0] for e in episodes])
        actions = policy.select_action(observation(task, states)).numpy()
        np.testing.assert_array_equal(actions, np.stack([e[t][2] for e in episodes]))
        np.testing.assert_array_equal(policy._modes, [e[t][1] for e in episodes])
    # without reset, a new episode would start in the mode the last one ended in
    assert np.any(policy._modes != task.cycle[0])  # an episode is in a later mode at the end
    policy.reset()
    first = np.stack([e[0][0] for e in episodes])
    np.testing.assert_array_equal(policy.select_action(observation(task, first)).numpy(),
                                  np.stack([e[0][2] for e in episodes]))
    np.testing.assert_array_equal(policy._modes, [e[0][1] for e in episodes])
    for env in envs:
        env.close()


def test_export_refuses_in_one_line(trained, tmp_path):
    out = tmp_path / "policy"
    out.mkdir()
    result = dipa("export-policy", "--dataset", trained, "--iter", 1, "--out", out, code=2)
    assert result.output.strip().splitlines() == [f"error: {out} exists; export-policy writes a new folder"]
    result = dipa("export-policy", "--dataset", trained, "--iter", 2, "--out", tmp_path / "p2", code=2)
    assert "no trained policies for iteration 2" in result.output and not (tmp_path / "p2").exists()
    result = dipa("export-policy", "--dataset", trained, "--iter", 1, "--seed", 9, "--out", tmp_path / "p3", code=2)
    assert "has no seed 9; its seeds are [0, 1]" in result.output and not (tmp_path / "p3").exists()


def test_a_policy_folder_with_a_network_missing_is_refused(trained, tmp_path):
    from safetensors.torch import load_file, save_file

    folder = tmp_path / "policy"
    dipa("export-policy", "--dataset", trained, "--iter", 1, "--out", folder)
    weights = load_file(folder / "model.safetensors")
    save_file({k: v for k, v in weights.items() if not k.startswith("networks.mode.")}, folder / "model.safetensors")
    with pytest.raises(RuntimeError, match="Missing key"):
        load(folder)
    config = json.loads((folder / "config.json").read_text())
    del config["system"]["networks"]["mode"]
    (folder / "config.json").write_text(json.dumps(config))
    from dipa_cli.errors import DipaError

    with pytest.raises(DipaError, match="a mode network is needed"):
        load(folder)


@pytest.mark.slow
def test_lerobot_eval_runs_the_exported_dipa_policy(trained, tmp_path, lerobot_plugins):
    folder = tmp_path / "policy"
    dipa("export-policy", "--dataset", trained, "--iter", 1, "--out", folder)
    out = tmp_path / "eval"
    done = subprocess.run([LEROBOT_EVAL, f"--policy.path={folder}", "--env.type=dipa", f"--env.dataset={trained}",
                           "--eval.n_episodes=2", "--eval.batch_size=2", "--env.render_mode=null",
                           f"--output_dir={out}"], capture_output=True, text=True, env=lerobot_plugins, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2
