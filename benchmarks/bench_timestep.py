"""pick_place's control step at other timesteps: physics time, the finger servo, contacts.

    python benchmarks/bench_timestep.py                 # the table in docs/tasks.md
    python benchmarks/bench_timestep.py --repeats 5 --episodes 0
    python benchmarks/bench_timestep.py --integrator implicitfast --timesteps 2.5,4,5

Each row keeps the phases of a control step (20 ms fingers, then the arm's ramp, then settling,
100 ms in all) at another timestep, contacts at twice the timestep (the stiffest MuJoCo
allows). Per row: physics CPU time per control step, from bare ``mj_step`` replays of recorded
undisturbed scripted episodes (as ``bench_env.py``), relative to 2 ms, medians of alternating
repeats; b = dt·kv/m of a finger; how often the left finger's velocity changes sign while it
opens in the first 0.3 s of an episode; the deepest contact penetration over that episode; and,
with ``--episodes`` > 0, the scripted operator's success % (mean steps) at σ = 0 and 10 mm
(Δθ disturbed in proportion, as in ``operator_success.py``).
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
    0.004: (5, 6, 2, 8),
    0.005: (4, 5, 2, 6),
}
NAMES = ("TIMESTEP", "FINGER_SUBSTEPS", "RAMP_CHUNKS", "RAMP_CHUNK_SUBSTEPS", "SETTLE_SUBSTEPS", "SOLREF")


def use(timestep: float, integrator: str = "Euler") -> None:
    """Set pick_place's control step to ``timestep`` and its integrator (for envs made from now on)."""
    from dipa_cli.tasks import pick_place

    for name, value in zip(NAMES, (timestep, *STEPS[timestep], 2 * timestep)):
        setattr(pick_place, name, value)
    scene = getattr(pick_place._scene_xml, "original", pick_place._scene_xml)
    if integrator == "Euler":
        pick_place._scene_xml = scene
    else:
        def with_integrator(*args, **kwargs):
            return scene(*args, **kwargs).replace('integrator="Euler"', f'integrator="{integrator}"')
        with_integrator.original = scene
        pick_place._scene_xml = with_integrator


def bare_cpu(env, episodes) -> float:
    """Physics CPU seconds per control step of the recorded episodes."""
    steps = sum(len(actions) for _, actions, _, _ in episodes)
    return bare_replay_seconds(env, [(seed, calls, None) for seed, _, calls, _ in episodes]) / steps


def finger_damping_rate(task) -> float:
    """kv/m of the left finger's servo in joint space (1/s)."""
    model = task.make_env().unwrapped.model
    actuator = model.actuator("theta")
    return -actuator.biasprm[2] * actuator.gear[0] ** 2 / model.body("finger_left").mass[0]


def servo_and_contacts(task) -> tuple[int, float]:
    """(sign changes of the left finger's velocity while it opens in the first 0.3 s, deepest
    contact in m) over undisturbed scripted episode 0."""
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode

    env = task.make_env()
    unwrapped = env.unwrapped
    dof = unwrapped.model.joint("finger_left").dofadr[0]
    samples = []

    class Watch:
        def __init__(self, mujoco):
            self._mujoco = mujoco

        def __getattr__(self, name):
            return getattr(self._mujoco, name)

        def mj_step(self, model, data, nstep=1):
            for _ in range(nstep):
                self._mujoco.mj_step(model, data)
                deepest = min((data.contact[i].dist for i in range(data.ncon)), default=0.0)
                samples.append((data.time, data.qvel[dof], deepest))

    unwrapped._mujoco = Watch(unwrapped._mujoco)
    run_operator_episode(task, env, load_operator("scripted", task), seed=0,
                         disturbance=Disturbance(None, len(task.action_names)),
                         rng=np.random.default_rng(0), iteration=1)
    t, v, deepest = np.array(samples).T
    moving = v[(t < 0.3) & (np.abs(v) > 1e-4)]
    return int(np.count_nonzero(np.diff(np.sign(moving)))), float(deepest.min())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--episodes", type=int, default=20, help="operator episodes per cell; 0 skips")
    parser.add_argument("--integrator", default="Euler", choices=["Euler", "implicitfast"],
                        help="of every row but the 2 ms reference, which stays Euler")
    parser.add_argument("--timesteps", default="2,2.5,3.33,4", help="ms, from " + ",".join(
        f"{1000 * t:.3g}" for t in STEPS))
    args = parser.parse_args()
    by_ms = {f"{1000 * t:.3g}": t for t in STEPS}
    try:
        rows = [by_ms[ms] for ms in args.timesteps.split(",") if ms != "2"]
    except KeyError as err:
        parser.error(f"no timestep {err} ms; choose from {', '.join(by_ms)}")

    from dipa_cli.tasks import load_task, pick_place

    current = pick_place.TIMESTEP
    try:
        relative = {}
        for n in (1, 2, 3):
            recorded = {}
            for timestep in [0.002, *rows]:
                use(timestep, "Euler" if timestep == 0.002 else args.integrator)
                task = load_task("pick_place", n_objects=n)
                env = task.make_env().unwrapped
                recorded[timestep] = (env, record(task, env, 4))
            times = {timestep: [] for timestep in recorded}
            for _ in range(args.repeats):
                for timestep, (env, episodes) in recorded.items():
                    times[timestep].append(bare_cpu(env, episodes))
            base = statistics.median(times[0.002])
            for timestep in recorded:
                relative[timestep, n] = statistics.median(times[timestep]) / base
        print(f"| timestep × steps | N = 1 | N = 2 | N = 3 | finger b | sign changes | deepest contact |"
              + (" success % (mean steps) at σ = 0 and 10 mm, N = 1, 2, 3 |" if args.episodes else ""))
        print("|---" * (7 + bool(args.episodes)) + "|")
        for timestep in [0.002, *rows]:
            finger, chunks, per_chunk, settle = STEPS[timestep]
            integrator = "Euler" if timestep == 0.002 else args.integrator
            use(timestep, integrator)
            task = load_task("pick_place", n_objects=1)
            flips, deepest = servo_and_contacts(task)
            cells = [f"{relative[timestep, n]:.2f}" for n in (1, 2, 3)]
            cells += [f"{timestep * finger_damping_rate(task):.2f}", str(flips), f"{-deepest * 1000:.1f} mm"]
            if args.episodes:
                cells.append("; ".join(operator_cells(sigma_mm, args.episodes) for sigma_mm in (0, 10)))
            label = f"{timestep * 1000:.3g} ms × {finger + chunks * per_chunk + settle}" + (
                f" {integrator}" if integrator != "Euler" else "")
            print(f"| {label}{' (now)' if timestep == current else ''} | {' | '.join(cells)} |", flush=True)
    finally:
        use(current, "Euler")


def operator_cells(sigma_mm: float, episodes: int) -> str:
    from operator_success import THETA_PER_CM, options_key, success_rate

    success_rate.cache_clear()  # the cache does not know the timestep
    cells = []
    for n in (1, 2, 3):
        rate, steps = success_rate("pick_place", options_key(n_objects=n, threshold="xl", partial_automation=True),
                                   episodes, sigma_mm, sigma_mm / 10 * THETA_PER_CM)
        cells.append(f"{100 * rate:.0f} ({steps:.0f})")
    return ", ".join(cells)


if __name__ == "__main__":
    main()
