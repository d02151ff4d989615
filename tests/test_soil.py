"""The heightfield soil model and the two soil tasks: conservation, hardness, envs, operators."""

import itertools
import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dipa_cli.operators.scripted import ScriptedOperator
from dipa_cli.rollout.episode import Disturbance, run_operator_episode
from dipa_cli.tasks import (
    load_task,
    soil_env,
    soil_fill,
    soil_flatten,
    task_from_config,
)
from dipa_cli.tasks.soil import Bucket, SoilGrid, SoilModel, cut_fraction

GRID = SoilGrid(nx=24, ny=20, cell=0.05, x0=-0.6, y0=-0.5)
BUCKET = Bucket(length=0.2, width=0.25, capacity=0.005, hold_angle=0.0, empty_angle=-0.1)
TASKS = ("soil_flatten", "soil_fill")


def small_model(relax_iterations=4):
    """A pile next to a rigid-walled hole on a small grid."""
    xs, ys = GRID.centres()
    base = np.where(xs > 0.3, -0.2, 0.0)
    model = SoilModel(GRID, base, BUCKET, repose_angle=math.radians(30), relax_iterations=relax_iterations)
    pile = 0.3 * np.maximum(0.0, 1.0 - np.hypot(xs + 0.2, ys) / 0.35)
    return model, base + pile


def stroke(model, z, theta=0.05, x_from=0.0, x_to=-0.4, steps=20):
    for x in np.linspace(x_from, x_to, steps):
        model.step(x, 0.0, z, theta)


def test_volume_is_conserved_to_rounding_through_cuts_carries_dumps_and_relaxation():
    model, surface = small_model()
    model.reset(surface, density=0.6)
    total = model.total_volume()
    rng = np.random.default_rng(3)
    loaded = spilled = 0
    for _ in range(3000):
        load = model.load
        x, y = rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4)
        model.step(x, y, rng.uniform(-0.25, 0.3), rng.uniform(-0.15, 0.1))
        loaded += model.load > load
        spilled += model.load < load
        assert abs(model.total_volume() - total) < 1e-12 * total
        assert np.all(model.height >= model.base - 1e-12)
    assert loaded > 100 and spilled > 100 and model.excavations > 50


def test_the_surface_relaxes_to_the_angle_of_repose_and_then_stays():
    model, _ = small_model()
    tower = model.base.copy()
    tower[10, 5] += 1.0  # one 1 m column of soil on flat ground
    model.reset(tower, density=0.65)
    for _ in range(400):
        model.step(10.0, 10.0, 1.0, 0.0)  # the bucket far away
    h = model.height
    limit = math.tan(math.radians(30)) * GRID.cell + 1e-3
    ground = model.base == 0
    steps = np.r_[np.abs(np.diff(h, axis=1))[ground[:, 1:] & ground[:, :-1]],
                  np.abs(np.diff(h, axis=0))[ground[1:] & ground[:-1]]]
    assert steps.max() <= limit and h.max() < 0.5
    settled = h.copy()
    model.step(10.0, 10.0, 1.0, 0.0)
    np.testing.assert_array_equal(model.height, settled)


def test_the_rigid_base_is_never_cut_nor_flowed_through():
    model, _ = small_model()
    model.reset(model.base.copy(), density=0.6)  # no soil at all, a hole with vertical walls
    bare = model.height.copy()
    stroke(model, z=-0.5, x_from=0.5, x_to=0.0)  # across the hole's wall
    for _ in range(20):
        model.step(10.0, 10.0, 1.0, 0.0)
    np.testing.assert_array_equal(model.height, bare)
    assert model.load == 0 and model.excavations == 0


def test_harder_soil_gives_less_per_pass():
    assert cut_fraction(0.60) > cut_fraction(0.65) > cut_fraction(0.70) > 0
    loads = []
    for density in (0.60, 0.65, 0.70):
        model, surface = small_model()
        model.reset(surface, density=density)
        stroke(model, z=0.15, steps=6)  # a pass that leaves the bucket part-full
        model.step(0.0, 0.4, 1.0, 0.05)  # lift out: the pass is over
        loads.append(model.load)
        assert model.excavations == 1
    assert loads[0] > loads[1] > loads[2] > 0
    assert loads[0] > 1.3 * loads[2]


def test_a_full_bucket_passes_through_and_the_load_falls_out_when_it_opens():
    model, surface = small_model(relax_iterations=0)
    model.reset(surface, density=0.6)
    stroke(model, z=0.0, steps=40)
    assert model.load == pytest.approx(BUCKET.capacity)
    before = model.height.copy()
    stroke(model, z=0.0, steps=10)
    np.testing.assert_array_equal(model.height, before)
    assert model.load == pytest.approx(BUCKET.capacity)
    model.step(0.45, 0.0, 0.5, -0.05)  # half open over the hole: half the load falls
    assert model.load == pytest.approx(BUCKET.capacity / 2)
    model.step(0.45, 0.0, 0.5, -0.1)
    assert model.load == 0
    rows, cols = model.footprint(0.45, 0.0)
    dumped = (model.height[rows, cols] - before[rows, cols]).sum() * GRID.cell_area
    assert dumped == pytest.approx(BUCKET.capacity)


# The tasks and their envs ---------------------------------------------------------------------

@pytest.mark.parametrize("name, options", [(n, o) for n in TASKS for o in (
    {}, {"partial_automation": False}, {"height_map": 4})])
def test_every_variant_passes_check_env_and_round_trips_its_config(name, options):
    task = load_task(name, **options)
    env = task.make_env()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (len(task.state_names),) and env.observation_space.contains(obs)
    assert task_from_config(name, task.config).config == task.config
    assert len(task.modes) == (1 if options.get("partial_automation") is False else len(task.pa_modes))
    env.close()


@pytest.mark.parametrize("name", TASKS)
def test_seeded_and_deterministic(name):
    task = load_task(name)
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, size=(60, 4)).astype(np.float32)

    def rollout(seed):
        env = task.make_env()
        states = [env.reset(seed=seed)[0]]
        states += [env.step(a)[0] for a in actions]
        return np.array(states), env.unwrapped.density

    (a, density_a), (b, density_b), (_, density_c) = rollout(5), rollout(5), rollout(6)
    np.testing.assert_array_equal(a, b)
    assert density_a == density_b != density_c
    assert 0.6 <= density_c <= 0.7


def test_automatic_actions_are_the_papers_velocities_applied_over_the_control_period():
    flatten, fill = load_task("soil_flatten"), load_task("soil_fill")
    state, fill_state = np.zeros(len(flatten.state_names), np.float32), np.zeros(len(fill.state_names))

    def paper(*v):
        return np.array(v, np.float32)

    np.testing.assert_array_equal(flatten.auto_action(1, state), paper(0.6, 0.0, 1.0, -0.1))
    np.testing.assert_array_equal(fill.auto_action(1, fill_state), paper(0.5, 0, 0, 0))
    np.testing.assert_array_equal(fill.auto_action(3, fill_state), paper(-0.5, 0, 0, 0))
    with pytest.raises(ValueError, match="manual"):
        fill.auto_action(2, fill_state)
    modes = np.array([0, 1, 2, 3, 1])
    batch = fill.auto_actions(modes, np.zeros((5, len(fill.state_names))))
    np.testing.assert_array_equal(batch, [np.zeros(4) if m in (0, 2) else fill.auto_action(m, None) for m in modes])
    assert flatten.fps == fill.fps == 10

    env = flatten.make_env()
    start, _ = env.reset(seed=0)
    dump = flatten.auto_action(1, start)
    for _ in range(2):
        state, *_ = env.step(dump)
    targets = env.unwrapped.data.act  # the servos' targets moved by v · 0.2 s, exactly
    np.testing.assert_allclose(targets - start[:4], dump * 0.2, atol=1e-6)
    lag = targets - state[:4]  # the joints follow 2 v / ω behind
    np.testing.assert_allclose(lag, 2 * dump / soil_env.SERVO_OMEGA, atol=2e-3)
    np.testing.assert_allclose(state[4:8], dump, atol=0.01)


def test_fill_moves_its_pile_by_up_to_2_cm_per_episode_and_flatten_keeps_the_papers():
    centres = {}
    for name in TASKS:
        env = load_task(name).make_env().unwrapped
        for seed in range(8):
            obs, info = env.reset(seed=seed)
            centre = info["pile_centre"]
            centres.setdefault(name, []).append(centre)
            site = env.site
            np.testing.assert_array_equal(env.soil.height, site.base + site.initial_soil(centre))
            assert np.hypot(obs[9] - centre[0], obs[10] - centre[1]) <= site.grid.cell  # the top is its centre's cell
        assert env.reset(seed=3)[1]["pile_centre"] == centres[name][3]
        env.close()
    fill = np.array(centres["soil_fill"]) - soil_fill.PILE_CENTRE
    assert np.all(np.abs(fill) <= soil_fill.PILE_SHIFT) and len({tuple(c) for c in fill}) == 8
    assert np.abs(fill).max() > soil_fill.PILE_SHIFT / 2
    assert set(centres["soil_flatten"]) == {soil_flatten.PILE_CENTRE}


def test_ahead_height_is_the_highest_surface_one_footprint_length_on_the_minus_x_side():
    task = load_task("soil_fill")
    env = task.make_env().unwrapped
    env.reset(seed=0)
    grid, bucket = soil_fill.GRID, soil_fill.BUCKET
    xs, ys = grid.centres()
    x, y = -0.205, 0.05  # no cell centre on the strip's edges
    strip = ((xs >= x - 1.5 * bucket.length) & (xs <= x - 0.5 * bucket.length)
             & (np.abs(ys - y) <= bucket.width / 2))
    env.soil.height[:] = np.where(strip, 0.0, 0.09)  # higher soil everywhere but the strip
    env.soil.height[strip.nonzero()[0][-1], strip.nonzero()[1][-1]] = 0.03
    env.data.qpos[:2] = x, y
    assert strip.sum() == 15  # 3 columns of 2 cm by the bucket's 5 rows
    assert env._observation()[task.index("ahead.height")] == pytest.approx(0.03)
    env.data.qpos[0] = -0.42  # the strip partly off the grid: what of it is on the grid
    env.soil.height[:] = 0.0
    env.soil.height[:, 0] = 0.02
    assert env._observation()[task.index("ahead.height")] == pytest.approx(0.02)
    env.close()


def test_fill_succeeds_only_with_more_than_85_percent_of_the_dump_area_covered():
    task = load_task("soil_fill")
    env = task.make_env().unwrapped
    env.reset(seed=0)
    cells = list(itertools.product(range(soil_fill.DUMP_ROWS.start, soil_fill.DUMP_ROWS.stop),
                                   range(soil_fill.DUMP_COLUMNS.start, soil_fill.DUMP_COLUMNS.stop)))
    for count, success in ((85, False), (86, True)):
        env.soil.height[:] = env.soil.base
        for r, c in cells[:count]:
            env.soil.height[r, c] = soil_fill.OCCUPIED_DEPTH
        obs = env._observation()
        assert task.occupancy(obs).mean() == pytest.approx(count / 100)
        assert env._success(obs) is success


def test_flatten_succeeds_when_the_work_areas_highest_cell_is_at_the_target():
    env = load_task("soil_flatten").make_env().unwrapped
    env.reset(seed=0)
    work = soil_flatten.SITE.pile_region
    for height, success in ((soil_flatten.TARGET_HEIGHT + 0.002, False), (soil_flatten.TARGET_HEIGHT, True)):
        env.soil.height[:] = np.where(work, np.minimum(env.soil.height, height), env.soil.base + 0.45)
        obs = env._observation()  # the hole, full to above the target, does not count
        assert env._success(obs) is success


# The scripted operators -----------------------------------------------------------------------

def run(task, seed=0, sigma=0.0):
    """An operator episode with σ = ``sigma`` × the action limit on every action dimension."""
    env = task.make_env()
    limit = np.asarray(env.unwrapped.site.action_limit)
    ep = run_operator_episode(task, env, ScriptedOperator(task), seed=seed,
                              disturbance=Disturbance((sigma * limit) ** 2, 4), rng=np.random.default_rng(seed),
                              iteration=1)
    return ep, env


def mode_runs(modes):
    return [int(m) for m, _ in itertools.groupby(modes)]


@pytest.mark.parametrize("name", TASKS)
def test_the_scripted_operator_succeeds_following_the_cycle_and_conserves_the_soil(name):
    task = load_task(name)
    for seed in range(2):
        env = task.make_env()
        env.reset(seed=seed)
        total = env.unwrapped.soil.total_volume()
        ep, env = run(task, seed=seed)
        assert ep.success and len(ep) < task.max_steps, f"seed {seed}: {len(ep)} steps"
        runs = mode_runs(ep.mode)
        cycle = list(task.cycle)
        assert runs == (cycle * len(runs))[:len(runs)] and runs.count(0) >= 2
        assert env.unwrapped.soil.total_volume() == pytest.approx(total, rel=1e-12)


@pytest.mark.parametrize("name", TASKS)
def test_next_mode_depends_on_state_and_mode_only(name):
    task = load_task(name)
    ep, _ = run(task, seed=3, sigma=0.1)
    judge = ScriptedOperator(task)
    previous = np.r_[task.cycle[0], ep.mode[:-1]]
    for t in np.random.default_rng(0).permutation(len(ep)):
        assert judge.next_mode(ep.state[t], int(previous[t])) == ep.mode[t]


@pytest.mark.parametrize("name", TASKS)
@pytest.mark.parametrize("sigma", [0.0, 0.1])
def test_the_manual_action_follows_from_what_the_action_policy_sees(name, sigma):
    """A new operator for every step (no memory at all), shown only the action policy's inputs
    (every other dimension NaN), gives the recorded clean action at every manual step, and
    answers the manual-action query in every manual mode at every state."""
    task = load_task(name)
    ep, _ = run(task, seed=7, sigma=sigma)
    hidden = [i for i, n in enumerate(task.state_names) if n not in task.action_policy_inputs]
    states = ep.state.copy()
    states[:, hidden] = np.nan
    phases = set()
    for state, mode, recorded in zip(states, ep.mode, ep.action):
        for manual in task.manual_modes:
            action = ScriptedOperator(task).manual_action(state, manual)
            assert action is not None and action.shape == (4,) and np.all(np.isfinite(action))
            if manual == mode:
                np.testing.assert_array_equal(action, recorded)
                phases.add(ScriptedOperator(task)._controller.phase(int(mode), state))
    assert {"approach", "lower", "stroke", "lift"} <= phases  # the episode digs, stroke and all
    if name == "soil_fill":
        assert {"to the point", "tip"} <= phases


def test_lift_past_carry_aims_the_lift_past_the_switch_and_leaves_the_switch_and_the_default_alone():
    from dipa_cli.tasks.base import TaskConfigError

    default, past = load_task("soil_fill"), load_task("soil_fill", lift_past_carry=True)
    assert "lift_past_carry" not in default.config  # the default's datasets stay byte-identical
    assert task_from_config("soil_fill", past.config).lift_past_carry is True
    with pytest.raises(TaskConfigError, match="lift_past_carry"):
        load_task("soil_fill", lift_past_carry="yes")
    ep, _ = run(default, seed=0)
    lifting = [t for t, (s, m) in enumerate(zip(ep.state, ep.mode))
               if m == 0 and ScriptedOperator(default)._controller.phase(0, s) == "lift"]
    assert lifting
    for t in lifting:
        state = ep.state[t]
        at, beyond = (ScriptedOperator(task).manual_action(state, 0) for task in (default, past))
        assert beyond[2] >= at[2] and beyond[3] >= at[3]  # toward a pose past the switch's (both may saturate)
        assert ScriptedOperator(past).next_mode(state, 0) == ScriptedOperator(default).next_mode(state, 0)
    switch = next(t for t in range(1, len(ep)) if ep.mode[t - 1] == 0 and ep.mode[t] == 1)
    at, beyond = (ScriptedOperator(task).manual_action(ep.state[switch - 1], 0) for task in (default, past))
    assert beyond[2] > at[2] and beyond[3] >= 0.5 > at[3]  # the last step before the switch: still lifting fast
    for partial_automation in (True, False):
        ep, _ = run(load_task("soil_fill", lift_past_carry=True, partial_automation=partial_automation), seed=1,
                    sigma=0.1)
        assert ep.success


def test_a_stroke_holds_the_edge_below_the_soil_ahead_and_ends_on_what_the_state_shows():
    task = load_task("soil_fill")
    controller = ScriptedOperator(task)._controller
    excavation = controller._excavation
    base = np.zeros(len(task.state_names), np.float32)
    base[[task.index("bucket.x"), task.index("pile.x")]] = -0.3, -0.25  # mid-stroke, 11 cm past its start
    base[[task.index("bucket.theta"), task.index("ahead.height"), task.index("bucket.z")]] = (
        excavation.dig_angle, 0.06, 0.031)

    def at(**values):
        state = base.copy()
        for key, value in values.items():
            state[task.index(key)] = value
        return controller.phase(0, state), controller.manual_action(0, state)

    phase, action = at()
    assert phase == "stroke" and action[0] == -excavation.stroke_speed  # 3 cm below the soil ahead: pull
    phase, action = at(**{"bucket.z": 0.052})
    assert phase == "stroke" and action[0] == 0  # 8 mm below it: lower first, to 3 cm below
    assert action[2] == pytest.approx(excavation.gain * (0.06 - excavation.depth - 0.052), rel=1e-5)
    assert at(**{"bucket.load": 0.5})[0] == "stroke"  # not enough yet
    assert at(**{"bucket.load": excavation.FULL})[0] == "lift"
    assert at(**{"bucket.load": 0.6, "bucket.z": 0.058})[0] == "lift"  # enough, and out of the soil
    assert at(**{"ahead.height": 0.004, "bucket.z": 0.0})[0] == "approach"  # no soil left ahead
    assert at(**{"bucket.x": -0.415})[0] == "approach"  # the end of the reach
    phase, action = at(**{"bucket.z": 0.07})  # pushed out of the soil: back down where it is
    assert phase == "lower" and np.all(action[:2] == 0) and action[2] < 0
    assert at(**{"bucket.z": 0.12})[0] == "approach"  # high up, away from the start
    assert at(**{"bucket.z": 0.12, "bucket.x": -0.19})[0] == "lower"  # high up, over the start


@pytest.mark.parametrize("name", TASKS)
def test_without_partial_automation_the_operator_does_the_automatic_segments_itself(name):
    with_pa, _ = run(load_task(name), seed=1)
    by_hand, _ = run(load_task(name, partial_automation=False), seed=1)
    assert by_hand.success and set(by_hand.mode.tolist()) == {0}
    np.testing.assert_array_equal(by_hand.state, with_pa.state)
    np.testing.assert_array_equal(by_hand.action, with_pa.action)


@pytest.mark.parametrize("name", TASKS)
def test_the_scripted_operator_recovers_from_a_moderate_disturbance(name):
    task = load_task(name)
    clean, _ = run(task, seed=4)
    for seed in (4, 5):
        ep, _ = run(task, seed=seed, sigma=0.1)
        assert ep.success, f"seed {seed} failed under disturbance"
        manual = np.isin(ep.mode, task.manual_modes)
        assert np.all(ep.disturbance[~manual] == 0) and np.abs(ep.disturbance[manual]).mean() > 0.01
    steps = min(len(clean), len(ep))
    assert not np.allclose(ep.action[:steps], clean.action[:steps], atol=0.05)  # feedback, not a replay


def test_the_drop_goes_where_the_dump_area_is_emptiest():
    task = load_task("soil_fill")
    controller = ScriptedOperator(task)._controller
    state = np.zeros(len(task.state_names), np.float32)
    centres = soil_fill.block_centres()
    np.testing.assert_allclose(controller.drop_point(state), centres[1, 1])  # empty: an inner block
    occupancy = np.zeros((soil_fill.BLOCKS, soil_fill.BLOCKS))
    occupancy[:3, :3] = 1.0
    first = task.index("dump.occupancy.0.0")
    state[first:first + occupancy.size] = occupancy.ravel()
    np.testing.assert_allclose(controller.drop_point(state), centres[3, 3])


def test_the_depth_camera_sees_the_rewritten_heightfield():
    import gymnasium

    env = gymnasium.make("dipa/SoilFill-v0", render_mode="depth_array").unwrapped
    env.reset(seed=0)
    camera_z = env.model.camera("top").pos[2]
    depths = []
    for height in (0.02, 0.06):
        env.soil.height[:] = height
        env.step(np.zeros(4, np.float32))  # the step rewrites model.hfield_data
        image = env.render()
        h, w = image.shape
        depths.append(float(np.median(image[h // 2 - 5:h // 2 + 5, w // 2 - 5:w // 2 + 5])))
    env.close()
    np.testing.assert_allclose(depths, [camera_z - 0.02, camera_z - 0.06], atol=2e-3)


@pytest.mark.parametrize("name, method", [("soil_flatten", "dipa"), ("soil_fill", "dart")])
def test_collect_records_soil_episodes_into_a_dataset(tmp_path, name, method):
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.rollout.collect import CollectConfig, collect

    summary = collect(CollectConfig(task=name, iteration=1, dataset=tmp_path / "ds", episodes=1, method=method))
    ds = DipaDataset.open(tmp_path / "ds")
    (ep,) = ds.episodes()
    assert summary.successes == 1 and ep.success
    assert ds.task_name == name and len(ds.modes) == (1 if method == "dart" else len(load_task(name).modes))
    assert ep.state.shape[1] == len(load_task(name).state_names)


# Learnability of the mode switches ------------------------------------------------------------

@pytest.mark.parametrize("name", TASKS)
@pytest.mark.parametrize("sigma", [0.0, 0.1])
def test_the_recorded_mode_follows_from_what_the_mode_policy_sees(name, sigma):
    """A new operator for every step (no memory at all), shown only the mode policy's inputs
    (every other dimension NaN), decides every recorded mode from the recorded state."""
    task = load_task(name)
    ep, _ = run(task, seed=6, sigma=sigma)
    hidden = [i for i, n in enumerate(task.state_names) if n not in task.mode_policy_inputs]
    states = ep.state.copy()
    states[:, hidden] = np.nan
    previous = np.r_[task.cycle[0], ep.mode[:-1]]
    decided = [ScriptedOperator(task).next_mode(s, int(m)) for s, m in zip(states, previous)]
    np.testing.assert_array_equal(decided, ep.mode)
    assert len(mode_runs(ep.mode)) > len(task.cycle)  # the episode goes round the cycle


@pytest.mark.parametrize("name", TASKS)
def test_a_mode_policy_trained_on_six_demonstrations_switches_where_the_operator_does(tmp_path, name):
    from dipa_cli.learning import LearnedSystem, TrainConfig, train_system
    from dipa_cli.methods import get_method

    task = load_task(name)
    episodes = [run(task, seed=seed)[0] for seed in range(8)]
    train_system(episodes[:6], task, get_method("bcpa"), TrainConfig(seed=0), tmp_path)
    system = LearnedSystem.load(tmp_path)
    for ep in episodes[6:]:
        mode, decoded = task.cycle[0], []
        for state in ep.state:  # the learned system's own previous decision is its current mode
            mode = system.decide_mode(state, mode)
            decoded.append(mode)
        learned = [t for t in range(1, len(ep)) if decoded[t] != decoded[t - 1]]
        operator = [t for t in range(1, len(ep)) if ep.mode[t] != ep.mode[t - 1]]
        assert mode_runs(decoded) == mode_runs(ep.mode)
        assert np.abs(np.subtract(learned, operator)).max() <= 1, (learned, operator)
