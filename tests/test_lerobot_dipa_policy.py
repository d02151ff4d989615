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
from dipa_cli.dataset import DipaDataset
from dipa_cli.learning.checkpoints import load_set
from dipa_cli.tasks import task_from_config

LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")


def dipa(*args, code=0):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == code, result.output
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Pick-and-place: four modes, two of them automatic, so that the cycle binds (from a mode
    the system may reach only one other) and the mode a row is in matters."""
    root = tmp_path_factory.mktemp("dipa-policy")
    dataset = root / "pick_place"
    dipa("collect", "--task", "pick_place", "--objects", 1, "--option", "pace=fast", "--iter", 1, "--episodes", 8,
         "--dataset", dataset)
    dipa("train", "--dataset", dataset, "--iter", 1, "--seeds", 2, "--epochs", 100, "--patience", 100)
    return dataset


def dataset_task(dataset: Path):
    ds = DipaDataset.open(dataset)
    return task_from_config(ds.task_name, ds.task_config)


def load(folder: Path):
    """What ``--policy.path=folder`` does: the config by its type, then the policy class of that type."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    import dipa_cli.learning.lerobot_dipa.configuration_dipa  # noqa: F401 - the plugin's registration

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
    task = dataset_task(trained)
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
    assert seen_modes & set(task.manual_modes) and seen_modes - set(task.manual_modes)  # manual and automatic steps
    env.close()


def test_each_row_of_a_batch_keeps_its_own_mode(trained, tmp_path):
    task = dataset_task(trained)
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
    # reset: the next step decides from the cycle's first mode again, not from where the rows are
    carried = policy._modes.copy()
    assert carried[0] != task.cycle[0]
    states = np.concatenate([ep.state for ep in DipaDataset.open(trained).iter_episodes()])
    from_first = system.decide_modes_each(states, np.full(len(states), task.cycle[0]))
    differs = np.flatnonzero(from_first != system.decide_modes_each(states, np.full(len(states), carried[0])))
    assert len(differs)  # states where the mode a row is in changes the decision
    policy.reset()
    policy.select_action(observation(task, states[[differs[0]] * 2]))
    assert policy._modes.tolist() == [from_first[differs[0]]] * 2
    for env in envs:
        env.close()


def test_the_decoding_chosen_at_export_is_the_one_that_runs(trained, tmp_path):
    """From a mode, constrained decoding reaches only the next mode of the cycle; free decoding
    any mode: on the dataset's states, from modes drawn at random, both as dipa decides them."""
    task = dataset_task(trained)
    system = load_set(trained, 1, task).systems[0]
    states = np.concatenate([ep.state for ep in DipaDataset.open(trained).iter_episodes()])
    current = np.random.default_rng(0).integers(0, len(task.modes), len(states))
    decided = {}
    for decoding in ("constrained", "free"):
        folder = tmp_path / decoding
        dipa("export-policy", "--dataset", trained, "--iter", 1, "--out", folder, "--decoding", decoding)
        policy = load(folder)
        policy._modes = current.copy()  # each row in its drawn mode
        actions = policy.select_action(observation(task, states)).numpy()
        decided[decoding] = policy._modes.copy()
        reference = system.decide_modes_each(states, current, decoding == "constrained")
        np.testing.assert_array_equal(decided[decoding], reference)
        manual = np.isin(reference, task.manual_modes)
        np.testing.assert_array_equal(actions[manual], system.manual_actions_each(states[manual], reference[manual]))
    assert np.any(decided["constrained"] != decided["free"])
    following = np.array([task.next_mode(int(m)) for m in current])
    assert np.all((decided["constrained"] == current) | (decided["constrained"] == following))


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
