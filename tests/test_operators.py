import itertools
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dipa_cli.operators import Operator, OperatorConfigError, available_operators, load_operator
from dipa_cli.operators.scripted import PickPlaceController, ScriptedOperator
from dipa_cli.rollout.episode import Disturbance, run_operator_episode
from dipa_cli.tasks import load_task, pick_place


def run(task, operator=None, seed=0, sigma_cm=0.0):
    """One operator episode with σ per step on the position dimensions."""
    operator = operator or ScriptedOperator(task)
    variances = [sigma_cm**2 if n in ("delta.x", "delta.y", "delta.z") else 0.0 for n in task.action_names]
    return run_operator_episode(task, task.make_env(), operator, seed=seed,
                                disturbance=Disturbance(variances, len(variances)),
                                rng=np.random.default_rng(seed), iteration=1)


def runs_of(modes):
    return [int(m) for m, _ in itertools.groupby(modes)]


@pytest.mark.parametrize("n", [1, 2, 3])
def test_scripted_operator_moves_every_box_following_the_mode_cycle(n):
    task = load_task("pick_place", n_objects=n)
    for seed in range(3):
        ep = run(task, seed=seed)
        assert ep.success, f"N={n} seed={seed} failed after {len(ep)} steps"
        assert runs_of(ep.mode) == [0, 1, 2, 3] * n + [0]
        assert ep.state[-1, -1] == n - 1
        # the paper's length, 100 to 500 steps, and a time limit with room for corrections
        assert 100 * n <= len(ep) <= 170 * n and len(ep) < task.max_steps / 1.3


@pytest.mark.parametrize("n", [1, 3])
def test_the_fast_pace_does_the_same_segments_in_a_third_of_the_steps(n):
    paper, fast = load_task("pick_place", n_objects=n), load_task("pick_place", n_objects=n, pace="fast")
    for seed in range(2):
        slow_ep, fast_ep = run(paper, seed=seed), run(fast, seed=seed)
        assert slow_ep.success and fast_ep.success
        assert runs_of(fast_ep.mode) == runs_of(slow_ep.mode)
        assert 2.5 * len(fast_ep) < len(slow_ep) and len(fast_ep) < fast.max_steps / 2
        for ep, limit in ((slow_ep, 0.5), (fast_ep, 3.0)):
            moves = np.abs(ep.action[np.isin(ep.mode, paper.manual_modes), :3])
            assert moves.max() == pytest.approx(limit)  # saturated, and never beyond
        automatic = ~np.isin(slow_ep.mode, paper.manual_modes)
        np.testing.assert_array_equal(np.abs(slow_ep.action[automatic, 0]), 5.0)  # the paper's moves


@pytest.mark.parametrize("threshold", ["xm", "xs"])
def test_mode_two_ends_where_the_threshold_is(threshold):
    task = load_task("pick_place", n_objects=2, threshold=threshold)
    for seed in range(2):
        ep = run(task, seed=seed)
        assert ep.success
        entering_place = np.flatnonzero((ep.mode[1:] == 3) & (ep.mode[:-1] == 2)) + 1
        x = ep.state[entering_place, 0]
        assert np.all(x > task.threshold_x) and np.all(x <= task.threshold_x + 5.1)


def test_next_mode_is_a_function_of_state_and_previous_mode_only():
    task = load_task("pick_place", n_objects=2)
    ep = run(task, seed=4, sigma_cm=0.5)
    judge = ScriptedOperator(task)  # fresh: no memory of the episode
    previous = np.r_[task.cycle[0], ep.mode[:-1]]
    for t in np.random.default_rng(0).permutation(len(ep)):
        assert judge.next_mode(ep.state[t], int(previous[t])) == ep.mode[t]


def test_without_partial_automation_it_does_the_automatic_segments_by_hand_identically():
    with_pa = run(load_task("pick_place", n_objects=2), seed=1)
    by_hand = run(load_task("pick_place", n_objects=2, partial_automation=False, operator_style="pa_segments"),
                  seed=1)
    assert by_hand.success and set(by_hand.mode.tolist()) == {0}
    np.testing.assert_array_equal(by_hand.state, with_pa.state)
    np.testing.assert_array_equal(by_hand.action, with_pa.action)
    assert (by_hand.action == pick_place.MOVE_UP_RIGHT_CLOSE).all(axis=1).sum() >= 2


@pytest.mark.parametrize("options", [{}, {"partial_automation": False},
                                     {"partial_automation": False, "operator_style": "pa_segments"}])
def test_recovers_from_a_moderate_disturbance_by_feedback(options):
    task = load_task("pick_place", n_objects=2, **options)
    clean = run(task, seed=2)
    for seed in (2, 3, 4):
        ep = run(task, seed=seed, sigma_cm=0.5)
        assert ep.success, f"seed {seed} failed under 5 mm disturbance"
        manual = np.isin(ep.mode, task.manual_modes)
        assert np.all(ep.disturbance[~manual] == 0) and np.abs(ep.disturbance[manual, :3]).mean() > 0.2
    disturbed = run(task, seed=2, sigma_cm=0.5)
    steps = min(len(clean), len(disturbed))
    assert not np.allclose(disturbed.action[:steps], clean.action[:steps], atol=0.05)  # not a replay


def _reach_state(task, dx, z=4.0):
    """A state in which the gripper is open, dx cm to the side of box 0, at height z."""
    state = np.zeros(len(task.state_names), np.float32)
    state[4:7] = (-25.0, 0.0, pick_place.BOX_HALF)
    state[0:4] = (-25.0 + dx, 0.0, z, 1.0)
    return state


def test_the_decision_to_lower_for_a_grasp_has_hysteresis():
    task = load_task("pick_place", n_objects=1)
    controller = PickPlaceController(task)
    between = _reach_state(task, dx=1.5)  # inside the band (lower below 1.0, abandon above 2.0)
    controller.start(1)
    assert controller.manual_action(1, between)[2] > 0  # not yet aligned: rise to hover
    controller.manual_action(1, _reach_state(task, dx=0.5))
    assert controller.manual_action(1, between)[2] < 0  # once lowering, a small slip does not stop it
    controller.manual_action(1, _reach_state(task, dx=2.5))
    assert controller.manual_action(1, between)[2] > 0


def test_switch_decisions_grasp_only_around_the_box_and_retry_after_a_missed_grasp():
    task = load_task("pick_place", n_objects=1)
    operator = ScriptedOperator(task)
    assert operator.next_mode(_reach_state(task, dx=0.3, z=2.0), 1) == 2
    assert operator.next_mode(_reach_state(task, dx=3.0, z=2.0), 1) == 1
    assert operator.next_mode(_reach_state(task, dx=0.3, z=6.0), 1) == 1
    carrying = np.array([0.0, 0.0, 10.0, 0.33, 0.0, 0.0, 10.5, 0.0], np.float32)
    assert operator.next_mode(carrying, 3) == 3
    over_target = carrying.copy()
    over_target[[0, 2, 4, 6]] = (30.0, 1.5, 30.4, 2.6)
    assert operator.next_mode(over_target, 3) == 0
    empty_handed = carrying.copy()
    empty_handed[3] = 0.0  # the fingers closed on nothing
    assert operator.next_mode(empty_handed, 3) == 0


@pytest.mark.parametrize("name, options", [("pick_place", {"n_objects": 1}),
                                           ("pick_place", {"n_objects": 3}),
                                           ("pick_place", {"n_objects": 2, "threshold": "xs"}),
                                           ("reach", {})])
def test_the_manual_action_query_answers_what_act_did_on_undisturbed_episodes(name, options):
    task = load_task(name, **options)
    judge = ScriptedOperator(task)  # fresh: no memory of the episodes
    for seed in range(3):
        ep = run(task, seed=seed)
        manual = np.flatnonzero(np.isin(ep.mode, task.manual_modes))
        assert len(manual) >= 5
        for t in manual:
            np.testing.assert_array_equal(judge.manual_action(ep.state[t], int(ep.mode[t])), ep.action[t])
        for t in np.flatnonzero(~np.isin(ep.mode, task.manual_modes)):  # where the Σ update asks
            assert all(judge.manual_action(ep.state[t], m) is not None for m in task.manual_modes)


def test_the_manual_action_query_depends_on_state_and_mode_only():
    task = load_task("pick_place", n_objects=2)
    ep = run(task, seed=4, sigma_cm=1.5)  # disturbed: the hysteresis of act has been exercised
    queries = [(t, m) for t in range(len(ep)) for m in task.manual_modes]
    expected = {q: ScriptedOperator(task).manual_action(ep.state[q[0]], q[1]) for q in queries}
    asked = ScriptedOperator(task)
    asked.reset(ep.state[0], rng=np.random.default_rng(0))
    for i in np.random.default_rng(1).permutation(len(queries)):
        t, m = queries[i]
        asked.act(ep.state[(t * 7) % len(ep)], m)  # act's memory moves in between
        np.testing.assert_array_equal(asked.manual_action(ep.state[t], m), expected[(t, m)])
    # Inside the hysteresis band act remembers that it was lowering; the query derives the memory
    # from the state, as on entering the mode: not aligned within the lower tolerance, so rise.
    operator = ScriptedOperator(task)
    operator.act(_reach_state(task, dx=0.5), 1)
    between = _reach_state(task, dx=1.5)
    assert operator.manual_action(between, 1)[2] > 0 > operator.act(between, 1)[2]


def test_who_cannot_answer_the_manual_action_query():
    task = load_task("pick_place", n_objects=1)
    state = _reach_state(task, dx=0.5)
    assert Operator.manual_action(PrematureGrasp(task, 1, 1), state, 1) is None  # the default
    segments = load_task("pick_place", n_objects=1, partial_automation=False, operator_style="pa_segments")
    assert ScriptedOperator(segments).manual_action(state, 0) is None  # its segment is memory
    with pytest.raises(ValueError, match="automatic"):
        ScriptedOperator(task).manual_action(state, 0)


class PrematureGrasp(Operator):
    """A scripted operator that makes the fatal mode error once: grasping before the reach."""

    kind = "scripted"

    def __init__(self, task, mistaken_mode, mistake_at):
        super().__init__(task)
        self.inner = ScriptedOperator(task)
        self.mistaken_mode, self.mistake_at, self.t = mistaken_mode, mistake_at, 0

    def reset(self, state, *, rng):
        self.inner.reset(state, rng=rng)
        self.t = 0

    def next_mode(self, state, mode):
        self.t += 1
        if self.t == self.mistake_at and mode == self.mistaken_mode:
            return self.task.next_mode(mode)
        return self.inner.next_mode(state, mode)

    def act(self, state, mode):
        return self.inner.act(state, mode)


def test_the_cycle_comes_round_to_a_new_reach_after_a_missed_grasp():
    task = load_task("pick_place", n_objects=1)
    ep = run(task, PrematureGrasp(task, mistaken_mode=1, mistake_at=13), seed=0)
    assert ep.success and runs_of(ep.mode)[:9] == [0, 1, 2, 3, 0, 1, 2, 3, 0]


def test_reach_operator_is_fast_and_recovers_from_a_missed_press():
    for pa in (True, False):
        task = load_task("reach", partial_automation=pa)
        env, operator = task.make_env(), ScriptedOperator(task)
        started = time.perf_counter()
        none = Disturbance(None, 3)
        episodes = [run_operator_episode(task, env, operator, seed=s, disturbance=none,
                                         rng=np.random.default_rng(s), iteration=1) for s in range(30)]
        assert time.perf_counter() - started < 5
        assert all(e.success for e in episodes) and max(len(e) for e in episodes) <= 15
    task = load_task("reach")
    missed = run(task, PrematureGrasp(task, mistaken_mode=0, mistake_at=1), seed=3)
    assert missed.success and runs_of(missed.mode) == [1, 0, 1]


def test_reach_operator_holds_up_under_one_centimetre_disturbance():
    task = load_task("reach")
    assert all(run(task, seed=s, sigma_cm=1.0).success for s in range(10))


def test_discovery_and_clear_errors():
    assert "scripted" in available_operators()
    task = load_task("reach")
    assert isinstance(load_operator("scripted", task), ScriptedOperator)
    assert load_operator("scripted", task, operator_id="pid-v1").id == "pid-v1"
    with pytest.raises(OperatorConfigError, match="unknown operator 'joystick'; available: .*scripted"):
        load_operator("joystick", task)
    with pytest.raises(OperatorConfigError, match="'scripted': .*speed.*; its options are operator_id"):
        load_operator("scripted", task, speed=2)
    with pytest.raises(OperatorConfigError,
                       match="no scripted operator for task 'juggle'; controllers are installed for .*reach"):
        ScriptedOperator(SimpleNamespace(name="juggle"))


class _ArrayPickPlaceController(PickPlaceController):
    """The pick-and-place controller written on arrays, as numpy reads it most plainly: the
    oracle of the scalar code, which must make the same decisions at the same precision."""

    def _current(self, state):
        unplaced = np.flatnonzero(~pick_place.resting_in_blue_area(self.task.objects(state)))
        return int(unplaced[0]) if len(unplaced) else None

    def finished(self, segment, state):
        gripper, current = self.task.gripper(state), self._current(state)
        if segment == 2:
            return bool(gripper[0] > self.task.threshold_x)
        if current is None:
            return False
        box = self.task.objects(state)[current]
        if segment == 0:
            return bool(gripper[0] <= box[0] + self.ARRIVED_X and gripper[3] >= self.OPEN_THETA)
        if segment == 1:
            dx, dy, z = self.GRASP_TOLERANCE
            return bool(abs(box[0] - gripper[0]) < dx and abs(box[1] - gripper[1]) < dy
                        and gripper[2] <= z and gripper[3] >= self.OPEN_THETA)
        lo, hi = self.HELD_THETA
        holds = (lo <= gripper[3] <= hi and np.all(np.abs(box[:2] - gripper[:2]) < 2.5)
                 and -2.0 <= box[2] - gripper[2] <= 3.0)
        over_target = (np.max(np.abs(self.task.targets[current] - box[:2])) < self.RELEASE_XY
                       and box[2] - pick_place.BOX_HALF <= self.RELEASE_BOTTOM_MAX)
        return bool(over_target or not holds)

    def manual_action(self, segment, state):
        gripper, current = self.task.gripper(state), self._current(state)
        action = np.zeros(4, np.float32)
        if current is None:
            return action
        box = self.task.objects(state)[current]
        if segment == 1:
            error = box[:2] - gripper[:2]
            self._update_lowering(np.max(np.abs(error)), self.REACH_LOWER, self.REACH_ABANDON)
            z_goal = self.GRASP_Z if self._lowering else self.HOVER_Z
            if np.max(np.abs(error)) > 2 * self.ARRIVED_X and gripper[2] < self.CLEAR_Z:
                error = np.zeros(2)
            action[3] = 1.0
        else:
            error = self.task.targets[current] - box[:2]
            self._update_lowering(np.max(np.abs(error)), self.PLACE_LOWER, self.PLACE_ABANDON)
            if self._lowering:
                z_goal = gripper[2] + self.RELEASE_BOTTOM - (box[2] - pick_place.BOX_HALF)
            else:
                z_goal = max(gripper[2], self.CARRY_Z)
            action[3] = -1.0
        limit = self.MAX_STEP[self.task.pace]
        action[:2] = np.clip(self.GAIN * error, -limit, limit)
        action[2] = np.clip(self.GAIN * (z_goal - gripper[2]), -limit, limit)
        return action


@pytest.mark.parametrize("n, pace", [(1, "paper"), (2, "fast"), (3, "paper")])
def test_the_scalar_controller_decides_and_acts_bit_for_bit_as_the_array_one(n, pace):
    task = load_task("pick_place", n_objects=n, pace=pace)
    states = np.concatenate([run(task, seed=seed, sigma_cm=sigma).state
                             for seed, sigma in ((0, 0.0), (1, 0.5), (2, 2.0), (3, 5.0))])
    # and states the episodes do not reach: boxes lifted, dropped, at the areas' edges
    rng = np.random.default_rng(n)
    moved = states[rng.choice(len(states), 300)].copy()
    moved[:, 4:-1] += rng.normal(0, 3, (300, 3 * n)).astype(np.float32)
    moved[:50, 4:-1:3] = np.float32(pick_place.BLUE_AREA[0])
    moved[50:100, 6:-1:3] = np.float32(pick_place.BOX_HALF + pick_place.REST_TOLERANCE)
    scalar, array = PickPlaceController(task), _ArrayPickPlaceController(task)
    for state in np.concatenate([states, moved]):
        for segment in range(4):
            assert scalar.finished(segment, state) == array.finished(segment, state)
            if segment in (1, 3):
                for lowering in (False, True):
                    scalar._lowering = array._lowering = lowering
                    assert scalar.manual_action(segment, state).tobytes() == \
                        array.manual_action(segment, state).tobytes()
                    assert scalar._lowering == array._lowering


def by_hand_task(n, pace="paper"):
    return load_task("pick_place", n_objects=n, partial_automation=False, pace=pace)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_by_hand_it_moves_every_box(n):
    task = by_hand_task(n)
    assert task.config["operator_style"] == "manual" and task.max_steps == pick_place.manual_step_limit(n)
    for seed in range(3):
        ep = run(task, seed=seed)
        assert ep.success, f"N={n} seed={seed} failed after {len(ep)} steps"
        assert set(ep.mode.tolist()) == {0} and ep.state[-1, -1] == n - 1
        # every motion at the pace's 0.5 cm per step: 55 cm there and back per box
        assert 200 * n <= len(ep) <= 300 * n


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 3), pace=st.sampled_from(["paper", "fast"]), seed=st.integers(0, 2**32 - 1),
       sigma=st.sampled_from([0.0, 0.3]))
def test_by_hand_no_label_changes_by_more_than_the_step_bound(n, pace, seed, sigma):
    """A property over seeds, N and pace: every action within the pace's step (θ within its
    rate), and in an undisturbed episode no change of the label from one step to the next beyond
    the step bound. (Disturbed, a correction may turn a saturated step round: the state jumped too.)"""
    task = by_hand_task(n, pace)
    step, rate = PickPlaceController.MAX_STEP[pace], PickPlaceController.THETA_RATE[pace]
    ep = run(task, seed=seed, sigma_cm=sigma)
    assert ep.success, f"seed {seed} σ {sigma} failed"
    assert np.abs(ep.action[:, :3]).max() == pytest.approx(step)  # saturated: the bound is the pace
    assert np.abs(ep.action[:, 3]).max() == pytest.approx(rate)
    if sigma == 0:
        jumps = np.abs(np.diff(ep.action, axis=0)).max(axis=1)
        assert jumps.max() <= step, f"seed {seed}: a jump of {jumps.max():.3f} at step {jumps.argmax() + 1}"


def test_the_segment_walk_jumps_where_by_hand_it_does_not():
    """The reason for the manual style: the former no-PA operator's grasp is one jump."""
    segments = run(load_task("pick_place", n_objects=1, partial_automation=False, operator_style="pa_segments"))
    assert np.abs(np.diff(segments.action, axis=0)).max() > 4.0


def test_by_hand_the_action_is_a_function_of_the_state():
    task = by_hand_task(2)
    episodes = [run(task, seed=seed, sigma_cm=sigma) for seed, sigma in ((0, 0.0), (5, 0.5))]
    fresh = ScriptedOperator(task)  # no memory of the episodes, queried out of order
    for ep in episodes:
        for t in np.random.default_rng(0).permutation(len(ep)):
            np.testing.assert_array_equal(fresh.act(ep.state[t], 0), ep.action[t])
            np.testing.assert_array_equal(fresh.manual_action(ep.state[t], 0), ep.action[t])


def test_by_hand_it_closes_in_place_lifts_once_held_and_rises_after_closing_on_nothing():
    task = by_hand_task(1)
    operator, rate = ScriptedOperator(task), PickPlaceController.THETA_RATE["paper"]
    around = _reach_state(task, dx=0.3, z=PickPlaceController.GRASP_Z)
    closing = operator.act(around, 0)
    assert closing[3] == -rate and np.abs(closing[:3]).max() < 0.25  # close where it is
    held = around.copy()
    held[3] = 0.33
    lifting = operator.act(held, 0)
    assert lifting[2] > 0 and lifting[3] == -rate and not lifting[:2].any()  # squeeze, straight up
    missed = around.copy()
    missed[3] = 0.0
    rising = operator.act(missed, 0)
    assert rising[2] > 0 and rising[3] == 0 and not rising[:2].any()  # up without opening
    above = _reach_state(task, dx=0.3, z=PickPlaceController.HOVER_Z)
    above[3] = 0.5
    assert operator.act(above, 0)[2] == 0 and operator.act(above, 0)[3] == rate  # open before going down
