"""Env steps/s against a bare ``mj_step`` loop of the same model, measured side by side.

    python benchmarks/bench_env.py
    python benchmarks/bench_env.py --repeats 7 --episodes 3

For each variant a few scripted-operator episodes are recorded once, together with every
``mj_step`` call the env made (the actuator targets at the call and its ``nstep``; a control
step is a few calls, the targets ramping, ``substeps`` physics steps in all). The env then
replays the actions open loop; the bare loop starts from the same reset state and makes the same
calls with the same targets. Both therefore compute the identical trajectory, and the ratio is
what the env's Python costs. Both run on ``env.unwrapped``, alternating; medians of the repeats,
in this process's CPU time (on a shared machine wall time also counts other work's turns).

pick_place's physics options are measured the same way: its env replayed with sleeping switched
off ("sleep" = rate with ÷ rate without), with the scene's former options, ``implicitfast``
and no sleeping ("vs former"), and in an env made with its former control step, 50 physics
steps of 2 ms and stiffer servos instead of 20 steps of 5 ms ("vs 2 ms"). Those replays leave
the recorded trajectory (sleeping bodies' residual motion, the integrators', timesteps' and
servos' differences), so they are the same actions, not bit-identical work.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

VARIANTS = [("pick_place", {"n_objects": 1}), ("pick_place", {"n_objects": 3}), ("reach", {})]


class StepRecorder:
    """Stands in for the mujoco module inside an env and logs each ``mj_step`` call."""

    def __init__(self, mujoco):
        self._mujoco = mujoco
        self.calls: list[tuple[np.ndarray, int]] = []

    def __getattr__(self, name):
        return getattr(self._mujoco, name)

    def mj_step(self, model, data, nstep=1):
        self.calls.append((data.ctrl.copy(), nstep))
        self._mujoco.mj_step(model, data, nstep=nstep)


def record(task, env, episodes: int) -> list[tuple[int, np.ndarray, list, np.ndarray]]:
    """(seed, executed actions, the env's mj_step calls, final qpos) of undisturbed scripted
    episodes."""
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode

    operator = load_operator("scripted", task)
    none = Disturbance(None, len(task.action_names))
    recorded = []
    for seed in range(episodes):
        ep = run_operator_episode(task, env, operator, seed=seed, disturbance=none,
                                  rng=np.random.default_rng(seed), iteration=1)
        mujoco, env._mujoco = env._mujoco, StepRecorder(env._mujoco)
        env.reset(seed=seed)
        for a in ep.executed_action:
            env.step(a)
        recorded.append((seed, ep.executed_action, env._mujoco.calls, env.data.qpos.copy()))
        env._mujoco = mujoco
    return recorded


def env_rate(env, episodes) -> float:
    steps, elapsed = 0, 0.0
    for seed, actions, _, _ in episodes:
        env.reset(seed=seed)
        started = time.process_time()
        for a in actions:
            env.step(a)
        elapsed += time.process_time() - started
        steps += len(actions)
    return steps / elapsed


def bare_replay_seconds(env, replays) -> float:
    """CPU seconds of the bare ``mj_step`` calls of recorded episodes, ``(seed, calls,
    final_qpos)`` each (``final_qpos`` None: not checked), replayed on the env's own model."""
    import mujoco

    model, data = env.model, env.data
    elapsed = 0.0
    for seed, calls, final_qpos in replays:
        env.reset(seed=seed)
        started = time.process_time()
        for ctrl, nstep in calls:
            data.ctrl[:] = ctrl
            mujoco.mj_step(model, data, nstep=nstep)
        elapsed += time.process_time() - started
        if final_qpos is not None and not np.array_equal(data.qpos, final_qpos):
            raise RuntimeError(f"the bare replay of seed {seed} left the recorded trajectory")
    return elapsed


def bare_rate(env, episodes) -> float:
    steps = sum(len(actions) for _, actions, _, _ in episodes)
    return steps / bare_replay_seconds(env, [(seed, calls, qpos) for seed, _, calls, qpos in episodes])


def awake_rate(env, episodes, integrator: int | None = None) -> float:
    """env_rate with sleeping switched off (and another integrator, if given), then restored."""
    import mujoco

    opt = env.model.opt
    flags, original = opt.enableflags, opt.integrator
    opt.enableflags = flags & ~int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    if integrator is not None:
        opt.integrator = integrator
    try:
        return env_rate(env, episodes)
    finally:
        opt.enableflags, opt.integrator = flags, original


FORMER_STEP = {"TIMESTEP": 0.002, "FINGER_SUBSTEPS": 10, "RAMP_CHUNKS": 5, "RAMP_CHUNK_SUBSTEPS": 5,
               "SETTLE_SUBSTEPS": 15, "SOLREF": 0.004, "ARM_OMEGA": 150.0, "FINGER_STIFFNESS": 4000.0}
"""pick_place's former control step: 50 physics steps of 2 ms, contacts of 4 ms, stiffer servos."""


@contextlib.contextmanager
def pick_place_settings(**settings):
    """pick_place's module constants set to ``settings`` (for envs made and stepped inside)."""
    from dipa_cli.tasks import pick_place

    saved = {name: getattr(pick_place, name) for name in settings}
    for name, value in settings.items():
        setattr(pick_place, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(pick_place, name, value)


def former_step_rate(task, episodes) -> float:
    """env_rate of the same actions in an env made with pick_place's former control step."""
    with pick_place_settings(**FORMER_STEP):
        env = task.make_env().unwrapped
        try:
            return env_rate(env, episodes)
        finally:
            env.close()


def sleeps(env) -> bool:
    import mujoco

    return bool(env.model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=4, help="recorded episodes per variant")
    args = parser.parse_args()

    import mujoco

    from dipa_cli.tasks import load_task

    print(f"{'variant':<28} {'env steps/s':>12} {'bare steps/s':>13} {'ratio':>6} {'sleep':>6} {'vs former':>10} "
          f"{'vs 2 ms':>8}")
    for name, options in VARIANTS:
        task = load_task(name, **options)
        env = task.make_env().unwrapped
        episodes = record(task, env, args.episodes)
        env_rates, bare_rates, awake_rates, former_rates, two_ms_rates = [], [], [], [], []
        for _ in range(args.repeats):
            env_rates.append(env_rate(env, episodes))
            bare_rates.append(bare_rate(env, episodes))
            if sleeps(env):
                awake_rates.append(awake_rate(env, episodes))
                former_rates.append(awake_rate(env, episodes, int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)))
                two_ms_rates.append(former_step_rate(task, episodes))
        e, b = statistics.median(env_rates), statistics.median(bare_rates)
        sleep = f"{e / statistics.median(awake_rates):.2f}" if awake_rates else "–"
        former = f"{e / statistics.median(former_rates):.2f}" if former_rates else "–"
        two_ms = f"{e / statistics.median(two_ms_rates):.2f}" if two_ms_rates else "–"
        label = f"{name} {' '.join(f'{k}={v}' for k, v in options.items())}"
        print(f"{label:<28} {e:>12.0f} {b:>13.0f} {e / b:>6.2f} {sleep:>6} {former:>10} {two_ms:>8}")
        env.close()


if __name__ == "__main__":
    main()
