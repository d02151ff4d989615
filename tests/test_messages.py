"""What a person reads after a common mistake: the option they meant, the task options that
differ and the option that fixes it, the commands that collect a missing iteration, a refusal
to replace policies later iterations were built on; and what they read after a collection, an
evaluation and a study."""

import shlex

import pytest
from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.tasks.registry import load_task


def dipa(*args, code=0):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert result.exit_code == code, (args, result.output, result.exception)
    return result


@pytest.mark.parametrize("command", [["collect", "--task", "reach"], ["train", "--dataset", "ds"],
                                     ["run", "--task", "reach"], ["evaluate", "--dataset", "ds"]])
def test_a_near_miss_option_names_the_vocabulary_it_may_mean(command):
    iters = dipa(*command, "--iters", 1, code=2).stderr
    assert iters.count("\n") == 1 and iters.startswith("error: no such option --iters; did you mean --iter ")
    assert "--iterations (how many iterations" in iters and "Missing option" not in iters
    episode = dipa(*command, "--episode", 1, code=2).stderr
    assert "did you mean --episodes (how many episodes" in episode and "--episode-ids (a list of episode" in episode


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    ds = tmp_path_factory.mktemp("messages") / "ds"
    return ds, dipa("collect", "--task", "pick_place", "--iter", 1, "--episodes", 2, "--dataset", ds).stdout


def test_collect_names_sigma_per_action_dimension_with_units(collected):
    _, out = collected
    task = load_task("pick_place")
    named = ", ".join(f"{name} 0 {unit}²" for name, unit in zip(task.action_names, task.action_units))
    assert f"Σ_1 (variance per action dimension: {named})" in out and ": 2 episodes, " in out


def test_a_task_option_mismatch_names_the_keys_and_the_fix(collected):
    ds, _ = collected
    err = dipa("collect", "--task", "pick_place", "--iter", 1, "--dataset", ds, "--threshold", "xs",
               "--option", "max_steps=300", code=2).stderr
    assert "max_steps 200 there, 300 asked; threshold \"xl\" there, \"xs\" asked" in err
    fix = err.split("collect with the dataset's (")[1].split(")")[0]
    assert fix == "--option max_steps=200 --option threshold=xl"
    dipa("collect", "--task", "pick_place", "--iter", 1, "--episodes", 1, "--dataset", ds, *shlex.split(fix))


def test_training_a_missing_iteration_prints_the_commands_that_collect_it_and_they_work(tmp_path):
    ds = tmp_path / "ds"
    dipa("collect", "--task", "pick_place", "--objects", 2, "--method", "bc", "--iter", 1, "--episodes", 1,
         "--dataset", ds)
    err = dipa("train", "--dataset", ds, "--iter", 3, code=2).stderr
    commands = err.split("next run ")[1].strip().split("; ")
    assert commands == [f"`dipa collect --task pick_place --dataset {ds} --iter 2 --method bc --option n_objects=2`"]
    dipa(*shlex.split(commands[0].strip("`"))[1:], "--episodes", 1)

    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 2, "--dataset", tmp_path / "reach")
    err = dipa("train", "--dataset", tmp_path / "reach", "--iter", 2, code=2).stderr
    assert err.split("next run ")[1].strip().split("; ") == [
        f"`dipa train --dataset {tmp_path / 'reach'} --iter 1`",
        f"`dipa update-disturbance --dataset {tmp_path / 'reach'} --iter 1`",
        f"`dipa collect --task reach --dataset {tmp_path / 'reach'} --iter 2`"]


def test_policies_a_later_iteration_was_built_on_are_replaced_only_with_force(tmp_path):
    ds = tmp_path / "ds"
    train = ["train", "--dataset", ds, "--iter", 1, "--seeds", 1, "--epochs", 2, "--device", "cpu"]
    dipa("collect", "--task", "reach", "--iter", 1, "--episodes", 2, "--dataset", ds)
    dipa(*train)
    dipa(*train)  # nothing built on it yet: replaced without a word
    dipa("update-disturbance", "--dataset", ds, "--iter", 1)
    before = sorted(p.name for p in (ds / "dipa" / "policies" / "iter-001").iterdir())
    err = dipa(*train, code=2).stderr
    assert "Σ_2 came from iteration 1's current policies" in err and "--force" in err
    assert sorted(p.name for p in (ds / "dipa" / "policies" / "iter-001").iterdir()) == before
    dipa("collect", "--task", "reach", "--iter", 2, "--episodes", 1, "--dataset", ds)
    assert "iteration 2's episodes and Σ_2 came from" in dipa(*train, code=2).stderr
    dipa(*train, "--force")


def test_a_study_summary_fits_a_terminal_of_100_columns(tmp_path):
    out = dipa("run", "--task", "pick_place", "--methods", "dipa,bc", "--iterations", 1, "--episodes", 1,
               "--runs", 1, "--test-episodes", 1, "--epochs", 2, "--workers", 1, "--option", "pace=fast",
               "--objects", 1, "--objects", 2, "--out", tmp_path / "study").stdout
    lines = out.splitlines()[1:]
    table = lines[:2 + 4]  # header, rule, a row per cell; then a note on each cell at 0 %
    assert max(map(len, lines)) <= 100, out
    variants = [line.split()[1:4] for line in table[2:]]
    assert variants == [["N", "=", "1"]] * 2 + [["N", "=", "2"]] * 2, out  # what differs, not the shared pace
    assert "(1 runs" not in out and "final success % [95 % interval]" in table[0]


def test_cameras_without_a_display_render_with_egl_or_say_in_one_line_what_to_set(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY",
                                                          "WAYLAND_DISPLAY")}
    env |= {"PYTHONPATH": str(Path(__file__).resolve().parents[1]), "HF_HUB_OFFLINE": "1"}
    args = [sys.executable, "-m", "dipa_cli", "collect", "--task", "reach", "--iter", "1", "--episodes", "1",
            "--camera", "overview", "--camera-size", "32x32", "--dataset"]
    done = subprocess.run([*args, str(tmp_path / "egl")], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert list((tmp_path / "egl" / "videos").rglob("*.mp4"))
    refused = subprocess.run([*args, str(tmp_path / "glfw")], env=env | {"MUJOCO_GL": "glfw"}, capture_output=True,
                             text=True, timeout=300)
    errors = [line for line in refused.stderr.splitlines() if line.startswith("error: ")]
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert errors == ["error: MuJoCo could not render offscreen with MUJOCO_GL=glfw: set MUJOCO_GL=egl (a GPU's "
                      "or Mesa's EGL) or MUJOCO_GL=osmesa, or run under a display"]
