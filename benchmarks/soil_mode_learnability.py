"""Can a learned mode policy reproduce the scripted soil operator's mode switches, and where do
learned soil systems fail?

    python benchmarks/soil_mode_learnability.py demos --task soil_fill --train 10 --test 10
    python benchmarks/soil_mode_learnability.py demos --task soil_fill --train 3 --level 0.1
    python benchmarks/soil_mode_learnability.py rollouts datasets/soil_fill-study
    python benchmarks/soil_mode_learnability.py action-error --task soil_fill --train 10 --test 10

``demos``: records ``--train`` + ``--test`` scripted episodes (env seeds 1000, 1001, ...; ε ~
N(0, diag((level · action limit)²)) on manual steps), checks that the operator's rule applied
to each recorded state by an operator with no memory gives the recorded mode, trains the
mode policy (BCPA's networks, default training settings, seed 1) on the first ``--train`` and
decodes the held-out episodes' recorded states with the constrained rule, the learned system's
previous decision as the current mode. Prints whether each held-out episode's switch sequence
is the operator's and, per transition, how many steps the learned switch comes after the
operator's.

``rollouts``: over the evaluations of a ``dipa run`` folder, judges each learned switch a → b
by the operator's rule (right when the rule ends mode a at the state before, at or after the
switch), counts the steps where the rule says "advance" and the system stays, and reports the
fullest bucket of mode 0 and the mode each failed episode ends in.

``action-error``: the held-out action error of an action policy (BCPA's, default training,
seed 1) trained on the first ``--train`` demonstrations, on the held-out ones' manual steps,
by the phase the operator's ``phase`` gives each state (RMS, in units of the operator's action
standard deviation); once on the whole state, once without ``ahead.height``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def record(task, episodes: int, level: float):
    """``episodes`` scripted episodes."""
    from dipa_cli.operators.scripted import ScriptedOperator
    from dipa_cli.rollout.episode import Disturbance, run_operator_episode

    env = task.make_env()
    limit = np.asarray(env.unwrapped.site.action_limit)
    operator = ScriptedOperator(task)
    out = [run_operator_episode(task, env, operator, seed=1000 + i, disturbance=Disturbance((level * limit) ** 2, 4),
                                rng=np.random.default_rng(i), iteration=1) for i in range(episodes)]
    env.close()
    return out


def train(task, episodes):
    from dipa_cli.learning import LearnedSystem, TrainConfig, train_system
    from dipa_cli.methods import get_method

    with tempfile.TemporaryDirectory() as folder:
        train_system(episodes, task, get_method("bcpa"), TrainConfig(seed=1), Path(folder))
        return LearnedSystem.load(Path(folder))


def switches(modes):
    return [(t, int(modes[t - 1]), int(modes[t])) for t in range(1, len(modes)) if modes[t] != modes[t - 1]]


def decoded_modes(system, task, states):
    """The learned system's constrained decisions along recorded states, each from its own
    previous decision."""
    mode, out = task.cycle[0], []
    for state in states:
        mode = system.decide_mode(state, mode)
        out.append(mode)
    return np.array(out)


def demos(args) -> None:
    from dipa_cli.operators.scripted import ScriptedOperator
    from dipa_cli.tasks import load_task

    task = load_task(args.task)
    episodes = record(task, args.train + args.test, args.level)
    mismatches = 0
    for ep in episodes:
        previous = np.r_[task.cycle[0], ep.mode[:-1]]
        mismatches += sum(ScriptedOperator(task).next_mode(s, int(m)) != mode
                          for s, m, mode in zip(ep.state, previous, ep.mode))
    print(f"{args.task}, level {args.level:g}: {sum(ep.success for ep in episodes)}/{len(episodes)} episodes succeed; "
          f"the rule from the recorded state alone differs from the recorded mode on {mismatches} of "
          f"{sum(len(ep) for ep in episodes)} steps")
    system = train(task, episodes[:args.train])
    same, delays = 0, defaultdict(list)
    for ep in episodes[args.train:]:
        operator, learned = switches(ep.mode), switches(decoded_modes(system, task, ep.state))
        if [s[1:] for s in operator] == [s[1:] for s in learned]:
            same += 1
            for (t, a, b), (u, _, _) in zip(operator, learned):
                delays[f"{a}→{b}"].append(u - t)
    print(f"mode policy trained on {args.train} episodes: held-out switch sequence = the operator's in "
          f"{same}/{args.test} episodes")
    for key, d in delays.items():
        d = np.array(d)
        print(f"  {key}: {len(d)} switches, learned step − operator's: 0 in {np.mean(d == 0):.0%}, "
              f"|·| ≤ 1 in {np.mean(abs(d) <= 1):.0%}, largest |·| {abs(d).max()}")


def rollouts(args) -> None:
    import pyarrow.parquet as pq

    from dipa_cli.operators.registry import controller_class
    from dipa_cli.tasks import load_task

    rows = defaultdict(list)
    found = sorted(Path(args.folder).glob("*/dipa/evaluations/iter-*/metrics.json"))
    if not found:
        sys.exit(f"error: no evaluations under {args.folder}")
    for path in found:
        metrics = json.loads(path.read_text())
        task = load_task(metrics["task"], **metrics["task_config"])
        rule = controller_class(task.name)(task)
        table = pq.read_table(path.parent / "rollouts.parquet",
                              columns=["training_seed", "episode", "mode", "state"]).to_pydict()
        episode = np.asarray(table["training_seed"]) * 1_000_000 + np.asarray(table["episode"])
        mode, state = np.asarray(table["mode"]), np.asarray(table["state"], np.float32)
        made, right, stays = Counter(), Counter(), Counter()
        fullest = []
        for e in np.unique(episode):
            m, s = mode[episode == e], state[episode == e]
            fullest.append(s[m == 0, task.index("bucket.load")].max(initial=0.0))
            for t in range(1, len(m)):
                a = int(m[t - 1])
                if m[t] != a:
                    made[(a, int(m[t]))] += 1
                    right[(a, int(m[t]))] += any(rule.finished(a, s[j]) for j in range(t - 1, min(t + 2, len(m))))
                elif rule.finished(a, s[t]) and not (t + 1 < len(m) and m[t + 1] != a):
                    stays[a] += 1
        ends = Counter(int(mode[episode == r["training_seed"] * 1_000_000 + r["episode"]][-1])
                       for r in metrics["per_episode"] if not r["success"])
        rows[(metrics["method"], metrics["iteration"])].append(
            dict(success=metrics["success_rate"], made=made, right=right, stays=stays, ends=ends,
                 fullest=float(np.mean(fullest))))
    print("| method | k | success (runs) | learned switches the rule makes within ±1 step | steps the rule "
          "advances and the system stays (by mode) | failures end in mode | fullest bucket in mode 0 |")
    print("|---|---|---|---|---|---|---|")
    for (method, k), runs in sorted(rows.items()):
        def total(key):
            return sum((r[key] for r in runs), Counter())
        made, right = total("made"), total("right")
        per = ", ".join(f"{a}→{b} {right[(a, b)]}/{n}" for (a, b), n in sorted(made.items()))
        fmt = ", ".join(f"{m}: {n}" for m, n in sorted(total("ends").items())) or "–"
        stays = ", ".join(f"{m}: {n}" for m, n in sorted(total("stays").items())) or "0"
        print(f"| {method} | {k} | {np.mean([r['success'] for r in runs]):.0%} "
              f"({', '.join(f'{r['success']:.0%}' for r in runs)}) | {sum(right.values())}/{sum(made.values())}"
              f"{f' ({per})' if per else ''} | {stays} | {fmt} | "
              f"{np.mean([r['fullest'] for r in runs]):.2f} |")


def action_error(args) -> None:
    from dipa_cli.operators.registry import controller_class
    from dipa_cli.tasks import load_task

    task = load_task(args.task)
    rule = controller_class(task.name)(task)
    episodes = record(task, args.train + args.test, args.level)
    manual = [np.isin(ep.mode, task.manual_modes) for ep in episodes]
    scale = np.concatenate([ep.action[k] for ep, k in zip(episodes[:args.train], manual)]).std(0)

    class WithoutAhead(type(task)):
        @property
        def action_policy_inputs(self):
            return tuple(n for n in super().action_policy_inputs if n != "ahead.height")

    print(f"{args.task}, level {args.level:g}, {args.train} training / {args.test} held-out episodes; "
          f"RMS action error / operator's action std, per dimension (x, y, z, θ), by the operator's phase:")
    for label, variant in (("state", task), ("state without ahead.height", WithoutAhead())):
        system = train(variant, episodes[:args.train])
        errors = defaultdict(list)
        for ep, k in zip(episodes[args.train:], manual[args.train:]):
            error = (system.manual_actions(ep.state[k], ep.mode[k]) - ep.action[k]) / scale
            phase = np.array([f"{task.modes[int(m)].name}: {rule.phase(int(m), s)}"
                              for s, m in zip(ep.state[k], ep.mode[k])])
            errors["all manual steps"].append(error)
            for name in np.unique(phase):
                errors[name].append(error[phase == name])
        print(f"  {label}:")
        for name, e in sorted(errors.items()):
            e = np.concatenate(e)
            print(f"    {name:24s} {len(e):5d} steps  {np.array2string(np.sqrt((e ** 2).mean(0)), precision=2)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("demos")
    p.add_argument("--task", default="soil_fill", choices=("soil_fill", "soil_flatten"))
    p.add_argument("--train", type=int, default=10)
    p.add_argument("--test", type=int, default=10)
    p.add_argument("--level", type=float, default=0.0, help="disturbance level c (σ = c × action limit)")
    p.set_defaults(run=demos)
    p = commands.add_parser("rollouts")
    p.add_argument("folder")
    p.set_defaults(run=rollouts)
    p = commands.add_parser("action-error")
    p.add_argument("--task", default="soil_fill", choices=("soil_fill", "soil_flatten"))
    p.add_argument("--train", type=int, default=10)
    p.add_argument("--test", type=int, default=10)
    p.add_argument("--level", type=float, default=0.0, help="disturbance level c (σ = c × action limit)")
    p.set_defaults(run=action_error)
    args = parser.parse_args()
    args.run(args)


if __name__ == "__main__":
    main()
