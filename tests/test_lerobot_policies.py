"""LeRobot's own policies on dipa data: ``lerobot-train`` on a dataset as dipa writes it, then
``dipa evaluate --lerobot-policy`` on the dipa task, next to BC in the report."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.errors import DipaError
from dipa_cli.learning.lerobot_policy import check_folder
from dipa_cli.rollout.seeding import episode_seed
from dipa_cli.tasks.registry import load_task

TINY_ACT = ["--policy.type=act", "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64",
            "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.n_vae_encoder_layers=1",
            "--policy.latent_dim=4", "--policy.chunk_size=10", "--policy.n_action_steps=10"]


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def lerobot_train(dataset: Path, out: Path, policy: list[str], steps: int = 2) -> Path:
    """``lerobot-train`` as a user runs it (offline, on the CPU); its last checkpoint's model folder."""
    command = [sys.executable, "-m", "lerobot.scripts.lerobot_train", "--dataset.repo_id=local/dipa",
               f"--dataset.root={dataset}", *policy, "--policy.device=cpu", "--policy.push_to_hub=false",
               f"--steps={steps}", "--batch_size=2", "--num_workers=0", f"--output_dir={out}",
               f"--save_freq={steps}", "--wandb.enable=false"]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"},
                          timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    return out / "checkpoints" / f"{steps:06d}" / "pretrained_model"


@pytest.mark.slow
def test_act_trained_by_lerobot_train_is_evaluated_next_to_bc(tmp_path):
    pytest.importorskip("accelerate")  # lerobot-train's one extra need (dipa[lerobot-train])
    dataset = tmp_path / "bc"
    code, _, err = run("collect", "--task", "pick_place", "--objects", 1, "--option", "pace=fast", "--method", "bc",
                       "--iter", 1, "--episodes", 3, "--dataset", dataset)
    assert code == 0, err
    model = lerobot_train(dataset, tmp_path / "act", TINY_ACT)

    code, out, err = run("evaluate", "--dataset", dataset, "--lerobot-policy", model, "--test-episodes", 2,
                         "--seed", 5)
    assert code == 0, err
    metrics = json.loads((dataset / "dipa/evaluations/lerobot-act/metrics.json").read_text())
    assert metrics["method"] == "lerobot-act" and metrics["episodes"] == 2
    assert metrics["lerobot_policy"]["type"] == "act" and metrics["lerobot_policy"]["path"] == str(model.resolve())
    assert metrics["task_config"]["partial_automation"] is False and metrics["test_seed"] == 5
    # the test episodes a dipa policy of this dataset would get
    assert [e["env_seed"] for e in metrics["per_episode"]] == [episode_seed(5, "evaluate", e)[0] for e in range(2)]
    assert all(e["steps"] >= 1 and e["mode_switches"] == 0 for e in metrics["per_episode"])

    code, _, err = run("train", "--dataset", dataset, "--iter", 1, "--seeds", 1, "--epochs", 3)
    assert code == 0, err
    code, _, err = run("evaluate", "--dataset", dataset, "--iter", 1, "--test-episodes", 2, "--seed", 5)
    assert code == 0, err
    bc = json.loads((dataset / "dipa/evaluations/iter-001/metrics.json").read_text())
    assert [e["env_seed"] for e in bc["per_episode"]] == [e["env_seed"] for e in metrics["per_episode"]]

    code, out, err = run("report", "--experiment", dataset, "--out", tmp_path / "report")
    assert code == 0, err
    rows = {line.split()[0] for line in out.splitlines() if line.strip()}
    assert {"bc", "lerobot-act"} <= rows


TINY_DIFFUSION = ["--policy.type=diffusion", "--policy.horizon=8", "--policy.n_action_steps=4",
                  "--policy.down_dims=[32,64]", "--policy.diffusion_step_embed_dim=32",
                  "--policy.num_inference_steps=5"]


@pytest.mark.slow
def test_diffusion_trained_by_lerobot_train_is_evaluated(tmp_path):
    pytest.importorskip("accelerate")
    pytest.importorskip("diffusers")  # dipa[lerobot-train], not in the dev install
    dataset = tmp_path / "dipa"
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--episodes", 3, "--dataset", dataset)
    assert code == 0, err
    model = lerobot_train(dataset, tmp_path / "diffusion", TINY_DIFFUSION)
    # a dataset of DIPA (with partial automation): the policy is evaluated without it
    code, _, err = run("evaluate", "--dataset", dataset, "--lerobot-policy", model, "--test-episodes", 1,
                       "--option", "max_steps=12")
    assert code == 0, err
    (stored,) = (dataset / "dipa/evaluations").iterdir()
    metrics = json.loads((stored / "metrics.json").read_text())
    assert stored.name == "lerobot-diffusion_max_steps-12" and metrics["method"] == "lerobot-diffusion"
    assert metrics["task_config"]["partial_automation"] is False and metrics["per_episode"][0]["steps"] >= 1


def policy_folder(root: Path, task, **config) -> Path:
    """The files lerobot-train writes for a policy of ``task``, with dummy weights (what is
    checked before anything is loaded)."""
    root.mkdir()
    features = {"observation.state": {"type": "STATE", "shape": [len(task.robot_state_names)]},
                "observation.environment_state": {"type": "ENV", "shape": [len(task.environment_state_names)]}}
    (root / "config.json").write_text(json.dumps({
        "type": "act", "input_features": features,
        "output_features": {"action": {"type": "ACTION", "shape": [len(task.action_names)]}}, **config}))
    steps = [{"registry_name": "to_batch_processor", "config": {}},
             {"registry_name": "normalizer_processor", "config": {}, "state_file": "normalizer.safetensors"}]
    (root / "policy_preprocessor.json").write_text(json.dumps({"name": "policy_preprocessor", "steps": steps}))
    (root / "policy_postprocessor.json").write_text(json.dumps({"name": "policy_postprocessor", "steps": []}))
    (root / "normalizer.safetensors").write_bytes(b"x")
    (root / "model.safetensors").write_bytes(b"x")
    return root


def edit_json(path: Path, change) -> None:
    value = json.loads(path.read_text())
    change(value)
    path.write_text(json.dumps(value))


HOSTILE = {
    "a step naming a class to import": (lambda d: edit_json(d / "policy_preprocessor.json", lambda p: p["steps"].append(
        {"class": "os.system"})), "dipa loads only"),
    "an unregistered step": (lambda d: edit_json(d / "policy_postprocessor.json", lambda p: p["steps"].append(
        {"registry_name": "tokenizer_processor"})), "tokenizer_processor"),
    "a statistics file outside the folder": (lambda d: edit_json(d / "policy_preprocessor.json", lambda p: p[
        "steps"][1].update(state_file="../normalizer.safetensors")), "not a plain name"),
    "a pickled model": (lambda d: (d / "model.safetensors").unlink() or (d / "model.bin").write_bytes(b"x"),
                        "model.safetensors is missing"),
    "a linked model": (lambda d: (d / "model.safetensors").unlink() or (d / "model.safetensors").symlink_to(
        d.parent / "elsewhere"), "symbolic link"),
    "another policy type": (lambda d: edit_json(d / "config.json", lambda c: c.update(type="pi0")), "'pi0'"),
    "state of another task": (lambda d: edit_json(d / "config.json", lambda c: c["input_features"][
        "observation.state"].update(shape=[7])), "its inputs are"),
    "a camera the task has not": (lambda d: edit_json(d / "config.json", lambda c: c["input_features"].update(
        {"observation.images.top": {"type": "VISUAL", "shape": [3, 64, 64]}})), "sees camera 'top'; task pick_place"),
    "a camera frame of another layout": (lambda d: edit_json(d / "config.json", lambda c: c["input_features"].update(
        {"observation.images.overview": {"type": "VISUAL", "shape": [64, 64, 3]}})), "not \\[3, height, width\\]"),
    "a camera frame larger than a render": (lambda d: edit_json(d / "config.json", lambda c: c["input_features"].update(
        {"observation.images.overview": {"type": "VISUAL", "shape": [3, 4800, 64]}})), "even sides"),
    "another action width": (lambda d: edit_json(d / "config.json", lambda c: c["output_features"][
        "action"].update(shape=[3])), "one action of 4"),
    "a config that is not JSON": (lambda d: (d / "config.json").write_text("{"), "config.json"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_a_policy_folder_is_checked_before_lerobot_reads_it(tmp_path, case):
    task = load_task("pick_place", pace="fast", partial_automation=False)
    folder = policy_folder(tmp_path / "model", task)
    check_folder(folder, task)  # the untouched folder passes
    change, message = HOSTILE[case]
    (tmp_path / "elsewhere").write_bytes(b"x")
    change(folder)
    with pytest.raises(DipaError, match=message):
        check_folder(folder, task)


def test_evaluate_refuses_a_bad_policy_folder_in_one_line_and_writes_nothing(tmp_path):
    sample = tmp_path / "sample"
    shutil.copytree(Path(__file__).resolve().parents[1] / "datasets" / "sample", sample)
    task = load_task("pick_place", pace="fast", partial_automation=False)
    folder = policy_folder(tmp_path / "model", task)
    edit_json(folder / "config.json", lambda c: c.update(type="pi0"))
    code, _, err = run("evaluate", "--dataset", sample, "--lerobot-policy", folder, "--test-episodes", 1)
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and "'pi0'" in err
    assert not (sample / "dipa/evaluations").exists()
    code, _, err = run("evaluate", "--dataset", sample, "--lerobot-policy", folder, "--iter", 1)
    assert code == 2 and "one of them" in err
    code, _, err = run("evaluate", "--dataset", sample)
    assert code == 2 and "one of them" in err


def test_lerobot_policy_inputs_are_the_dataset_features(tmp_path):
    """What the policy is fed at a step is what lerobot-train read for that state."""
    from dipa_cli.dataset import DipaDataset

    ds = DipaDataset.open(Path(__file__).resolve().parents[1] / "datasets" / "sample")
    task = load_task(ds.task_name, **ds.task_config)
    features = ds.info["features"]
    state = np.arange(len(task.state_names), dtype=np.float32)
    robot = [task.state_names.index(n) for n in features["observation.state"]["names"]]
    environment = [task.state_names.index(n) for n in features["observation.environment_state"]["names"]]
    from dipa_cli.learning.lerobot_policy import LeRobotPolicy

    policy = LeRobotPolicy(tmp_path, task, None, None, None, "act", 0)
    np.testing.assert_array_equal(state[policy._robot], state[robot])
    np.testing.assert_array_equal(state[policy._environment], state[environment])


def test_a_policy_with_camera_inputs_sees_the_envs_render_of_each_step(tmp_path):
    """Each step's frame is the env's render of the state the action is asked for, at the policy's
    frame size, as LeRobotDataset gives frames (C, H, W in [0, 1])."""
    import torch

    from dipa_cli.learning.lerobot_policy import LeRobotPolicy, check_folder

    task = load_task("pick_place", pace="fast", partial_automation=False)
    folder = policy_folder(tmp_path / "model", task)
    edit_json(folder / "config.json", lambda c: c["input_features"].update(
        {"observation.images.overview": {"type": "VISUAL", "shape": [3, 48, 64]}}))
    check_folder(folder, task)

    seen = []

    class Recording:
        def select_action(self, batch):
            seen.append(batch)
            return torch.zeros(len(task.action_names))

    policy = LeRobotPolicy(folder, task, Recording(), lambda b: b, lambda a: a, "act", 0, {"overview": (48, 64)})
    with pytest.raises(DipaError, match="sees camera overview"):
        policy.manual_action(np.zeros(len(task.state_names), np.float32), 0)
    env = task.make_env()
    policy.watch(env)
    state, _ = env.reset(seed=3)
    for _ in range(2):
        policy.manual_action(state, 0)
        want = env.unwrapped.render_cameras(("overview",), 64, 48)["overview"]
        got = seen[-1]["observation.images.overview"]
        assert got.shape == (3, 48, 64) and got.dtype == torch.float32 and 0 <= got.min() and got.max() <= 1
        np.testing.assert_array_equal(np.rint(got.permute(1, 2, 0).numpy() * 255).astype(np.uint8), want)
        state, *_ = env.step(np.array([2.0, 0.0, 0.0, 0.0], np.float32))
    assert not np.array_equal(seen[0]["observation.images.overview"], seen[1]["observation.images.overview"])
    env.close()


@pytest.mark.slow
def test_act_trained_on_a_camera_dataset_is_evaluated_with_the_camera(tmp_path):
    """Record with a camera, lerobot-train ACT on it (images among its inputs), evaluate it."""
    pytest.importorskip("accelerate")
    dataset = tmp_path / "bc"
    code, _, err = run("collect", "--task", "reach", "--method", "bc", "--iter", 1, "--episodes", 2,
                       "--camera", "overview", "--camera-size", "64x48", "--dataset", dataset)
    assert code == 0, err
    model = lerobot_train(dataset, tmp_path / "act", [*TINY_ACT, "--policy.pretrained_backbone_weights=null"])
    config = json.loads((model / "config.json").read_text())
    assert config["input_features"]["observation.images.overview"]["shape"] == [3, 48, 64]
    code, _, err = run("evaluate", "--dataset", dataset, "--lerobot-policy", model, "--test-episodes", 1)
    assert code == 0, err
    metrics = json.loads((dataset / "dipa/evaluations/lerobot-act/metrics.json").read_text())
    assert metrics["episodes"] == 1 and metrics["per_episode"][0]["steps"] >= 1
