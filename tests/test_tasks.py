import json
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dipa_cli.tasks import TaskConfigError, available_tasks, load_task, pick_place, reach, task_from_config
from dipa_cli.tasks.pick_place import PickPlaceTask
from dipa_cli.tasks.reach import ReachTask

PICK_PLACE_VARIANTS = [dict(n_objects=n, threshold=t, partial_automation=pa)
                       for n in (1, 2, 3) for t in ("xl", "xm", "xs") for pa in (True, False)]
VARIANTS = ([("pick_place", v) for v in PICK_PLACE_VARIANTS]
            + [("reach", {"partial_automation": pa}) for pa in (True, False)])


def _id(variant):
    name, options = variant
    return name + "-" + "-".join(str(v) for v in options.values())


@pytest.mark.parametrize("variant", VARIANTS, ids=_id)
def test_every_variant_passes_the_gymnasium_checker(variant):
    name, options = variant
    task = load_task(name, **options)
    env = task.make_env()
    assert env.spec.max_episode_steps == task.max_steps
    assert env.observation_space.shape == (len(task.state_names),)
    assert env.action_space.shape == (len(task.action_names),)
    assert np.all(np.isfinite(env.observation_space.low)) and np.all(np.isfinite(env.observation_space.high))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space.*")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_importing_tasks_and_building_specs_does_not_import_mujoco():
    code = ("import sys, numpy as np\n"
            "from dipa_cli.tasks import load_task\n"
            "t = load_task('pick_place', n_objects=3)\n"
            "t.state_names, t.modes, t.auto_action(0, np.zeros(len(t.state_names), np.float32))\n"
            "load_task('reach').auto_action(1, np.zeros(5))\n"
            "assert 'mujoco' not in sys.modules, 'mujoco was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name,options", [("pick_place", {"n_objects": 3}), ("reach", {})])
def test_same_seed_same_actions_give_identical_trajectories(name, options):
    task = load_task(name, **options)
    env = task.make_env()
    space = env.action_space
    actions = np.random.default_rng(0).uniform(space.low, space.high, (25, space.shape[0]))

    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        return np.stack([obs] + [env.step(a)[0] for a in actions])

    first, again, other = rollout(7), rollout(7), rollout(8)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], other[0])


def test_initial_boxes_get_uniform_two_cm_noise_around_their_row():
    task = PickPlaceTask(n_objects=3)
    env = task.make_env()
    starts = np.stack([task.objects(env.reset(seed=s)[0]) for s in range(40)])
    offsets = starts[..., :2] - np.stack([np.full(3, pick_place.PICK_X), pick_place.row_y(3)], axis=1)
    assert np.all(np.abs(offsets) <= pick_place.INITIAL_NOISE)
    assert offsets.std() > 0.8  # U(-2, 2) has std 1.15
    np.testing.assert_allclose(starts[..., 2], pick_place.BOX_HALF, atol=1e-3)


def test_one_action_unit_is_one_centimetre_and_theta_opens_in_one_step():
    env = PickPlaceTask().make_env()
    obs, _ = env.reset(seed=0)
    after = env.step(np.array([5.0, -3.0, 2.0, 1.0], np.float32))[0]
    np.testing.assert_allclose(after[:3] - obs[:3], [5.0, -3.0, 2.0], atol=0.05)
    assert obs[3] == pytest.approx(0, abs=1e-3) and after[3] == pytest.approx(1, abs=0.01)
    np.testing.assert_allclose(env.unwrapped.data.qpos[0] - 0.3, 0.05, atol=5e-4)  # metres


def test_one_box_rests_in_blue_area_as_the_array_test_says_at_every_precision():
    # the bounds themselves, and the floats just beside them, in float32 and in float64
    bounds = [(20.0, 40.0), (-20.0, 20.0), (-5.0, float(np.float32(2.3)))]
    values = []
    for low, high in bounds:
        axis = []
        for v in (low, high):
            for dtype in (np.float32, np.float64):
                b = dtype(v)
                axis += [b, np.nextafter(b, dtype(-np.inf)), np.nextafter(b, dtype(np.inf))]
        axis += [np.float64(2.3), np.nan]
        values.append(axis)
    boxes = np.array([(x, y, z) for x in values[0][:4] + [30.0] for y in values[1][:4] + [0.0]
                      for z in values[2]])
    for dtype in (np.float32, np.float64):
        typed = boxes.astype(dtype)
        expected = pick_place.resting_in_blue_area(typed)
        assert expected.any() and not expected.all()
        assert [pick_place.rests_in_blue_area(*box) for box in typed] == expected.tolist()
        assert [pick_place.rests_in_blue_area(*box) for box in typed.tolist()] == expected.tolist()


def test_success_needs_every_box_resting_inside_the_blue_area():
    inside, lifted, outside = [30, 0, 2.0], [30, 0, 2.5], [19, 0, 2.0]
    np.testing.assert_array_equal(pick_place.resting_in_blue_area(np.array([inside, lifted, outside])),
                                  [True, False, False])
    env = PickPlaceTask(n_objects=2).make_env()
    env.reset(seed=0)
    data = env.unwrapped.data
    data.qpos[5:8] = np.array(inside) / 100
    obs, reward, terminated, *_ = env.step(np.zeros(4, np.float32))
    assert obs[-1] == 1 and not terminated
    data.qpos[12:15] = np.array([35, 10, 2.0]) / 100
    obs, reward, terminated, *_ = env.step(np.zeros(4, np.float32))
    assert obs[-1] == 2 and terminated and reward == 1.0


def test_pick_place_modes_cycle_and_automatic_actions_follow_the_paper():
    task = PickPlaceTask(n_objects=2)
    assert [(m.name, m.manual) for m in task.modes] == [
        ("move_left_open", False), ("reach", True), ("move_up_right_close", False), ("place", True)]
    assert task.cycle == (0, 1, 2, 3) and task.next_mode(3) == 0 and task.manual_modes == (1, 3)
    state = np.zeros(len(task.state_names), np.float32)
    np.testing.assert_array_equal(task.auto_action(0, state), [-5, 0, 0, 1])
    np.testing.assert_array_equal(task.auto_action(2, state), [5, 0, 3, -1])
    assert task.auto_action(0, state).dtype == np.float32
    with pytest.raises(ValueError, match="manual"):
        task.auto_action(1, state)
    modes = np.array([0, 1, 2, 3, 0])
    states = np.random.default_rng(0).normal(size=(5, len(task.state_names)))
    expected = [np.zeros(4) if task.is_manual(int(m)) else task.auto_action(int(m), s)
                for m, s in zip(modes, states)]
    np.testing.assert_array_equal(task.auto_actions(modes, states), expected)


def test_without_partial_automation_there_is_one_manual_mode_seeing_everything():
    task = PickPlaceTask(n_objects=2, partial_automation=False)
    assert [(m.id, m.manual) for m in task.modes] == [(0, True)] and task.cycle == (0,)
    assert not task.partial_automation and task.action_policy_inputs == task.state_names


@pytest.mark.parametrize("n", [1, 2, 3])
def test_pick_place_state_and_action_names(n):
    task = PickPlaceTask(n_objects=n)
    assert len(task.state_names) == 4 + 3 * n + 1 and len(set(task.state_names)) == len(task.state_names)
    assert task.state_names[:4] == ("gripper.x", "gripper.y", "gripper.z", "gripper.theta")
    assert task.state_names[-1] == "n_moved" and f"object{n - 1}.z" in task.state_names
    assert task.action_names == ("delta.x", "delta.y", "delta.z", "delta.theta")
    assert task.action_policy_inputs == tuple(s for s in task.state_names if s != "gripper.theta")
    assert task.mode_policy_inputs == task.state_names
    assert task.fps == 10 and task.pace == "paper" and task.config["pace"] == "paper"
    assert task.max_steps == 200 * n and PickPlaceTask(n_objects=n, pace="fast").max_steps == 100 * n + 50
    assert PickPlaceTask(n_objects=n, pace="fast", max_steps=70).max_steps == 70


def test_reach_is_a_two_mode_task():
    task = ReachTask()
    assert [(m.name, m.manual) for m in task.modes] == [("reach", True), ("press", False)]
    assert task.cycle == (0, 1) and task.next_mode(1) == 0
    np.testing.assert_array_equal(task.auto_action(1, np.zeros(5)), reach.PRESS)
    assert len(task.state_names) == 5 and len(task.action_names) == 3
    assert reach.pressing(12.0, 0.0, 1.0, 12.0, 2.0) and not reach.pressing(12.0, 0.0, 3.0, 12.0, 2.0)
    assert not reach.pressing(12.0, 0.0, 1.0, 12.0, 3.0)


@pytest.mark.parametrize("name,options", [
    ("pick_place", {}), ("pick_place", {"n_objects": 3, "threshold": "xs"}),
    ("pick_place", {"partial_automation": False, "max_steps": 90}), ("pick_place", {"pace": "fast"}),
    ("reach", {}), ("reach", {"partial_automation": False, "max_steps": 12})])
def test_config_round_trips(name, options):
    task = load_task(name, **options)
    config = json.loads(json.dumps(task.config))
    assert type(task)(**config).config == task.config
    assert task_from_config(name, config).config == task.config


def test_max_steps_override_reaches_the_env_time_limit():
    env = ReachTask(max_steps=5).make_env()
    env.reset(seed=0)
    truncated = [env.step(np.zeros(3, np.float32))[3] for _ in range(5)]
    assert truncated == [False] * 4 + [True]


def test_discovery_lists_and_loads_tasks():
    assert {"pick_place", "reach"} <= set(available_tasks())
    assert isinstance(load_task("pick_place", n_objects=2), PickPlaceTask)


@pytest.mark.parametrize("name,options,message", [
    ("juggle", {}, "unknown task 'juggle'; available: .*pick_place"),
    ("pick_place", {"n_objects": 4}, "^task 'pick_place': n_objects must be 1, 2 or 3, got 4$"),
    ("pick_place", {"n_objects": 2.0}, "n_objects must be 1, 2 or 3, got 2.0"),
    ("pick_place", {"threshold": "xxl"}, "threshold must be one of xl, xm, xs"),
    ("pick_place", {"partial_automation": "yes"}, "partial_automation must be true or false"),
    ("pick_place", {"max_steps": 0}, "max_steps must be a positive integer"),
    ("pick_place", {"pace": "slow"}, "^task 'pick_place': pace must be one of paper, fast, got 'slow'$"),
    ("pick_place", {"colour": "red"}, "task 'pick_place': .*colour.*; its options are n_objects, threshold"),
    ("reach", {"n_objects": 2}, "task 'reach': .*n_objects"),
])
def test_bad_names_and_options_raise_one_line_task_config_errors(name, options, message):
    with pytest.raises(TaskConfigError, match=message) as err:
        load_task(name, **options)
    assert "\n" not in str(err.value)


def test_task_from_config_rejects_a_non_mapping():
    with pytest.raises(TaskConfigError, match="config must be a mapping"):
        task_from_config("reach", ["partial_automation"])


def test_env_ids_are_registered_with_time_limits():
    assert [gymnasium.spec(f"dipa/PickPlace{n}-v0").max_episode_steps for n in (1, 2, 3)] == [200, 400, 600]
    assert gymnasium.spec("dipa/Reach-v0").max_episode_steps == 40


def test_rgb_array_render():
    env = PickPlaceTask(n_objects=2).make_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 10


def _array_step(env, action):
    """The pick-and-place control step written on arrays: the oracle of the env's scalar code."""
    import mujoco

    model, data = env.model, env.data
    a = np.minimum(np.maximum(action, -pick_place.ACTION_LIMIT), pick_place.ACTION_LIMIT)
    env._theta_ctrl[0] = min(max(env._theta_ctrl[0] + a[3], 0.0), 1.0)
    mujoco.mj_step(model, data, nstep=pick_place.FINGER_SUBSTEPS)
    start = env._arm_ctrl.copy()
    low, high = model.actuator_ctrlrange[:3].T
    goal = np.minimum(np.maximum(env._arm_qpos + a[:3] * pick_place.UNIT_M, low), high)
    ramp = (np.arange(1, pick_place.RAMP_CHUNKS + 1) / pick_place.RAMP_CHUNKS)[:, None]
    for targets in start + ramp * (goal - start):
        env._arm_ctrl[:] = targets
        mujoco.mj_step(model, data, nstep=pick_place.RAMP_CHUNK_SUBSTEPS)
    mujoco.mj_step(model, data, nstep=pick_place.SETTLE_SUBSTEPS)
    n = env.n_objects
    obs = np.empty(4 + 3 * n + 1, np.float32)
    obs[0:3] = env._arm_qpos
    obs[3] = (env._finger_qpos[0] + env._finger_qpos[1]) / (2 * pick_place.FINGER_TRAVEL)
    boxes = obs[4:-1].reshape(n, 3)
    boxes[:] = env._box_qpos[:, :3]
    obs[:-1] /= pick_place.UNIT_M
    obs[-1] = np.count_nonzero(pick_place.resting_in_blue_area(boxes))
    return obs


@pytest.mark.parametrize("n", [1, 3])
def test_the_env_steps_bit_for_bit_as_its_array_formulation(n):
    scalar, array = (PickPlaceTask(n_objects=n).make_env().unwrapped for _ in range(2))
    rng = np.random.default_rng(n)
    for episode in range(2):
        assert np.array_equal(scalar.reset(seed=episode)[0], array.reset(seed=episode)[0])
        for t in range(60):
            action = rng.normal(0, 4, 4) * [1, 1, 1, 0.3]  # beyond the limits at times
            action = action.astype(["<f8", "<f4", ">f4", "<f2", "<i8"][t % 5])  # as numpy promotes each
            obs = scalar.step(action)[0]
            assert obs.tobytes() == _array_step(array, action).tobytes()
            assert np.array_equal(scalar.data.qpos, array.data.qpos)
            assert np.array_equal(scalar.data.ctrl, array.data.ctrl)
