"""pick_place's control step at other timesteps and servo stiffnesses: physics time, the
servos, contacts, the scripted operator.

    python benchmarks/bench_timestep.py                 # the table in docs/tasks.md
    python benchmarks/bench_timestep.py --repeats 5 --episodes 0
    python benchmarks/bench_timestep.py --integrator implicitfast --rows 4-stiff

Each row keeps the phases of a control step (20 ms fingers, then the arm's ramp, then settling,
100 ms in all) at its timestep, contacts at twice the timestep (the stiffest MuJoCo allows),
and the servos stiff (the scene's former ones: arm ω = 150 rad/s, fingers 4000 N/m), with soft
fingers (today's: 1000 N/m) or all soft (the arm 100 rad/s too). Per row: physics CPU time per
control step, from bare ``mj_step`` replays of recorded undisturbed scripted episodes (as ``bench_env.py``), relative
to the former 2 ms step with stiff servos, medians of alternating repeats; b = dt·kv/m of the
arm and of a finger; how often the left finger's velocity changes sign while it opens in the
first 0.3 s of an episode, and how often an arm joint's velocity changes sign from one physics
step to the next (per 1000 steps it moves); the arm's median speed at the end of a control
step; how far the gripper falls short of a (5, −3, 2) cm move in one step from rest; the
median and deepest finger-box penetration over that episode (N = 1); in how many of
a grid of 245 misalignments the automatic grasp lifts the box (``grasps_lifted``); and, with
``--episodes`` > 0, the scripted operator's success % (mean steps) at σ = 0 and 10 mm (Δθ
disturbed in proportion, as in ``operator_success.py``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_env import bare_replay_seconds, record  # noqa: E402

STEPS = {  # timestep: finger, ramp chunks, steps per chunk, settle
    0.002: (10, 5, 5, 15),
    0.0025: (8, 5, 4, 12),
    1 / 300: (6, 5, 3, 9),
    0.004: (5, 5, 2, 10),
    0.005: (4, 5, 2, 6),
}
"""The 4 ms step ramps over 40 ms and settles for 40 (at the others 50 and 30): 50 ms is no whole
number of steps, and a 30 ms settle left the arm 0.6 mm short of a 5 cm move."""
SERVOS = {"stiff": (150.0, 4000.0), "soft-fingers": (150.0, 1000.0), "soft": (100.0, 1000.0)}
"""Arm ω (rad/s), finger stiffness (N/m)."""
ROWS = {f"{1000 * t:.3g}-{servos}": (t, servos) for t in STEPS for servos in SERVOS}
REFERENCE = "2-stiff"
NAMES = ("TIMESTEP", "FINGER_SUBSTEPS", "RAMP_CHUNKS", "RAMP_CHUNK_SUBSTEPS", "SETTLE_SUBSTEPS", "SOLREF",
         "ARM_OMEGA", "FINGER_STIFFNESS")


def use(row: str, integrator: str = "Euler") -> None:
    """Set pick_place's control step, servos and integrator to ``row``'s (for envs made from now on)."""
    from dipa_cli.tasks import pick_place

    timestep, servos = ROWS[row]
    for name, value in zip(NAMES, (timestep, *STEPS[timestep], 2 * timestep, *SERVOS[servos])):
        setattr(pick_place, name, value)
    scene = getattr(pick_place._scene_xml, "original", pick_place._scene_xml)
    if integrator == "Euler":
        pick_place._scene_xml = scene
    else:
        def with_integrator(*args, **kwargs):
            return scene(*args, **kwargs).replace('integrator="Euler"', f'integrator="{integrator}"')
        with_integrator.original = scene
        pick_place._scene_xml = with_integrator


def current_row() -> str:
    from dipa_cli.tasks import pick_place

    servos = next(k for k, v in SERVOS.items() if v == (pick_place.ARM_OMEGA, pick_place.FINGER_STIFFNESS))
    return f"{1000 * pick_place.TIMESTEP:.3g}-{servos}"


def bare_cpu(env, episodes) -> float:
    """Physics CPU seconds per control step of the recorded episodes."""
    steps = sum(len(actions) for _, actions, _, _ in episodes)
    return bare_replay_seconds(env, [(seed, calls, None) for seed, _, calls, _ in episodes]) / steps


def damping_rates(task) -> tuple[float, float]:
    """kv/m of the arm's X servo and of the left finger's servo in joint space (1/s)."""
    model = task.make_env().unwrapped.model
    arm, finger = model.actuator("x"), model.actuator("theta")
    arm_mass = model.body("hand").mass[0] + model.body("finger_left").mass[0] + model.body("finger_right").mass[0]
    return (-arm.biasprm[2] / arm_mass,
            -finger.biasprm[2] * finger.gear[0] ** 2 / model.body("finger_left").mass[0])


def servos_and_contacts(task) -> dict:
    """Over undisturbed scripted episode 0: sign changes of the left finger's velocity while it
    opens in the first 0.3 s; sign changes of the arm joints' velocities per 1000 physics steps
    in which they move; the arm's median speed at the end of a control step (m/s); the median
    and the deepest finger-box penetration (m)."""
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode

    env = task.make_env()
    unwrapped = env.unwrapped
    model = unwrapped.model
    finger = model.joint("finger_left").dofadr[0]
    arm = [model.joint(name).dofadr[0] for name in "xyz"]
    fingers = {model.geom("finger_left").id, model.geom("finger_right").id}
    samples, arm_velocity, penetrations, step_end_speeds = [], [], [], []

    class Watch:
        def __init__(self, mujoco):
            self._mujoco = mujoco

        def __getattr__(self, name):
            return getattr(self._mujoco, name)

        def mj_step(self, model, data, nstep=1):
            for _ in range(nstep):
                self._mujoco.mj_step(model, data)
                samples.append((data.time, data.qvel[finger]))
                arm_velocity.append(data.qvel[arm].copy())
                penetrations.extend(-c.dist for c in data.contact[:data.ncon]
                                    if {c.geom1, c.geom2} & fingers and c.dist < 0)

    unwrapped._mujoco = Watch(unwrapped._mujoco)
    step = unwrapped.step

    def watched_step(action):
        out = step(action)
        step_end_speeds.append(np.abs(unwrapped.data.qvel[arm]).max())
        return out

    unwrapped.step = watched_step
    run_operator_episode(task, env, load_operator("scripted", task), seed=0,
                         disturbance=Disturbance(None, len(task.action_names)),
                         rng=np.random.default_rng(0), iteration=1)
    t, v = np.array(samples).T
    opening = v[(t < 0.3) & (np.abs(v) > 1e-4)]
    velocity = np.array(arm_velocity)
    moving = np.abs(velocity) > 1e-4
    alternating = (np.sign(velocity[1:]) != np.sign(velocity[:-1])) & moving[1:] & moving[:-1]
    return {"finger_flips": int(np.count_nonzero(np.diff(np.sign(opening)))),
            "arm_flips": 1000 * np.count_nonzero(alternating) / max(np.count_nonzero(moving), 1),
            "step_end_speed": float(np.median(step_end_speeds)),
            "penetration": float(np.median(penetrations)) if penetrations else 0.0,
            "deepest": max(penetrations, default=0.0)}


def move_shortfall(task) -> float:
    """How far (m, the largest axis) the gripper falls short of a (5, −3, 2) cm move in one
    control step from the reset state."""
    from dipa_cli.tasks import pick_place

    env = task.make_env().unwrapped
    before = env.reset(seed=0)[0]
    after = env.step(np.array([5.0, -3.0, 2.0, 0.0], np.float32))[0]
    env.close()
    return float(np.max(np.abs(after[:3] - before[:3] - (5.0, -3.0, 2.0)))) * pick_place.UNIT_M


def grasps_lifted(task) -> tuple[int, int]:
    """The automatic grasp (mode 2's action, three steps) from an open gripper lowered beside a
    resting box, over a grid of misalignments |dx| ≤ 1.5 cm, |dy| ≤ 1.8 cm and fingertip heights
    0.5–2.5 cm: (lifted with the box held, grid size)."""
    import itertools

    import mujoco

    from dipa_cli.tasks import pick_place

    env = task.make_env().unwrapped
    box = np.array([pick_place.PICK_X, 0.0])
    grid = list(itertools.product(np.linspace(-1.5, 1.5, 7), np.linspace(-1.8, 1.8, 7), np.linspace(0.5, 2.5, 5)))
    lifted = 0
    for dx, dy, z in grid:
        env.reset(seed=0)
        env._box_qpos[0, :2] = box * pick_place.UNIT_M
        env._arm_qpos[:] = env._arm_ctrl[:] = np.array([box[0] + dx, box[1] + dy, 8.0]) * pick_place.UNIT_M
        env._theta_ctrl[0] = 1.0
        env._finger_qpos[:] = pick_place.FINGER_TRAVEL * pick_place.UNIT_M
        mujoco.mj_forward(env.model, env.data)
        for _ in range(30):  # down to z at 5 mm per step, open
            env.step(np.array([0, 0, max(z - env._arm_qpos[2] / pick_place.UNIT_M, -0.5), 0], np.float32))
        for _ in range(3):
            obs = env.step(pick_place.MOVE_UP_RIGHT_CLOSE)[0]
        held_theta = 0.15 < obs[3] < 0.6
        lifted += bool(obs[6] > pick_place.BOX_HALF + 3.0 and held_theta)
    env.close()
    return lifted, len(grid)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--episodes", type=int, default=20, help="operator episodes per cell; 0 skips")
    parser.add_argument("--integrator", default="Euler", choices=["Euler", "implicitfast"],
                        help=f"of every row but the {REFERENCE} reference, which stays Euler")
    parser.add_argument("--rows", default="2.5-stiff,4-stiff,4-soft-fingers,5-soft-fingers,5-soft",
                        help="timestep (ms) and servos of each row, from " + ",".join(ROWS))
    args = parser.parse_args()
    rows = [row for row in args.rows.split(",") if row != REFERENCE]
    unknown = [row for row in rows if row not in ROWS]
    if unknown:
        parser.error(f"no row {unknown[0]}; choose from {', '.join(ROWS)}")

    from dipa_cli.tasks import load_task

    current = current_row()
    integrators = {REFERENCE: "Euler", **{row: args.integrator for row in rows}}
    try:
        relative = {}
        for n in (1, 2, 3):
            recorded = {}
            for row, integrator in integrators.items():
                use(row, integrator)
                task = load_task("pick_place", n_objects=n)
                env = task.make_env().unwrapped
                recorded[row] = (env, record(task, env, 4))
            times = {row: [] for row in recorded}
            for _ in range(args.repeats):
                for row, (env, episodes) in recorded.items():
                    times[row].append(bare_cpu(env, episodes))
            base = statistics.median(times[REFERENCE])
            for row in recorded:
                relative[row, n] = statistics.median(times[row]) / base
        print("| timestep × steps, servos | N = 1 | N = 2 | N = 3 | arm b | finger b | finger sign changes "
              "| arm sign changes ‰ | arm speed at step end | 5 cm move short by | finger-box penetration (deepest) "
              "| grasps lifted |"
              + (" success % (mean steps) at σ = 0 and 10 mm, N = 1, 2, 3 |" if args.episodes else ""))
        print("|---" * (12 + bool(args.episodes)) + "|")
        for row, integrator in integrators.items():
            timestep, servos = ROWS[row]
            finger, chunks, per_chunk, settle = STEPS[timestep]
            use(row, integrator)
            task = load_task("pick_place", n_objects=1)
            seen = servos_and_contacts(task)
            arm_rate, finger_rate = damping_rates(task)
            cells = [f"{relative[row, n]:.2f}" for n in (1, 2, 3)]
            cells += [f"{timestep * arm_rate:.2f}", f"{timestep * finger_rate:.2f}", str(seen["finger_flips"]),
                      f"{seen['arm_flips']:.0f}", f"{seen['step_end_speed'] * 1000:.1f} mm/s",
                      f"{move_shortfall(task) * 1000:.2f} mm",
                      f"{seen['penetration'] * 1000:.2f} mm ({seen['deepest'] * 1000:.1f} mm)",
                      "{} / {}".format(*grasps_lifted(task))]
            if args.episodes:
                cells.append("; ".join(operator_cells(sigma_mm, args.episodes) for sigma_mm in (0, 10)))
            label = f"{timestep * 1000:.3g} ms × {finger + chunks * per_chunk + settle}, {servos}" + (
                f" {integrator}" if integrator != "Euler" else "")
            print(f"| {label}{' (now)' if row == current else ''} | {' | '.join(cells)} |", flush=True)
    finally:
        use(current, "Euler")


def operator_cells(sigma_mm: float, episodes: int) -> str:
    from operator_success import THETA_PER_CM, options_key, success_rate

    success_rate.cache_clear()  # the cache does not know the scene's settings
    cells = []
    for n in (1, 2, 3):
        rate, steps = success_rate("pick_place", options_key(n_objects=n, threshold="xl", partial_automation=True),
                                   episodes, sigma_mm, sigma_mm / 10 * THETA_PER_CM)
        cells.append(f"{100 * rate:.0f} ({steps:.0f})")
    return ", ".join(cells)


if __name__ == "__main__":
    main()
