"""SHA-256 of scripted pick_place episodes (states, actions, disturbances, modes), to check that
a change to the operator leaves them byte-identical: run it with the code before and after and
compare the lines.

    PYTHONPATH=OLD_CHECKOUT python benchmarks/operator_hashes.py > before.txt
    PYTHONPATH=.            python benchmarks/operator_hashes.py > after.txt && diff before.txt after.txt

Variants: with partial automation at N = 1, 2, 3, and without it with the options given by
``--no-pa-option KEY=VALUE`` (none by default). Each variant: ``--episodes`` episodes, env seed
i, undisturbed and at σ = 1 cm per axis (σ_θ = 0.2 rad), ε drawn from ``default_rng([i, 1])``.
"""

from __future__ import annotations

import argparse
import hashlib
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def episodes_hash(options: dict, episodes: int, sigma: float) -> str:
    from dipa_cli.operators import load_operator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode
    from dipa_cli.tasks import load_task

    task = load_task("pick_place", **options)
    env, operator = task.make_env(), load_operator("scripted", task)
    disturbance = Disturbance([sigma**2] * 3 + [(sigma / 5) ** 2], 4)
    digest = hashlib.sha256()
    for i in range(episodes):
        episode = run_operator_episode(task, env, operator, seed=i, disturbance=disturbance,
                                       rng=np.random.default_rng([i, 1]), iteration=1)
        for array in (episode.state, episode.action, episode.disturbance, episode.mode):
            digest.update(np.ascontiguousarray(array).tobytes())
        digest.update(bytes([episode.success]))
    env.close()
    return digest.hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--no-pa-option", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    no_pa = dict(option.split("=", 1) for option in args.no_pa_option)
    for partial_automation, extra in ((True, {}), (False, no_pa)):
        for n in (1, 2, 3):
            options = {"n_objects": n, "partial_automation": partial_automation, **extra}
            for sigma in (0.0, 1.0):
                print(f"{options} σ={sigma:g}: {episodes_hash(options, args.episodes, sigma)}", flush=True)


if __name__ == "__main__":
    main()
