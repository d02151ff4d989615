"""Why learned soil-filling systems fail: action error, mode error, horizon and how far each test
episode gets, per method, from the evaluations of ``dipa run`` folders.

    python benchmarks/soil_fill_diagnosis.py FOLDER [FOLDER ...] [--iteration K] [--demos 10] [--csv-dir DIR]

For every run's iteration-K evaluation (default: each run's last) and every test episode:

- **how far it gets**: the dump area's occupied cells at its last recorded state (success needs
  86 of 100), the drops it completed (switches 2 → 3; without partial automation, the segments the
  operator walks along the same states), the fullest bucket it carried in the excavation;
- **horizon**: its steps (the limit is the task's ``max_steps``), its manual steps, whether the
  evaluation's stall rule ended it;
- **mode error**: its first wrong switch (the evaluation's ``first_wrong_switch``: a switch the
  scripted judge would not make), with the operator's phase of the state it left; its first
  *missed* switch: the first step from which the judge advances for ``MISSED`` steps in a row and
  the system stays; the mode and operator's phase it ends in;
- **action error on its own states**: RMS, per action dimension, of the learned action minus the
  scripted operator's at the same state and mode (without partial automation, minus the action of
  an operator walking its segments along the episode's states), in units of the operator's action
  standard deviation on the held-out demonstrations below.

And for every run's iteration-K systems on ``--demos`` held-out undisturbed demonstrations (env
seeds 1000, 1001, ...; the operator's own states): the same action error, and the mode policy
decoded along the recorded states from its own previous decision (the evaluation's rule): how
many of these episodes get the operator's switch sequence, and the wrong-mode steps more than one
step from any operator switch.

Prints one markdown table per folder; with ``--csv-dir``, writes ``episodes.csv`` (one row per
test episode), ``summary.csv`` (the table) and ``action-error-by-phase.csv`` there.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from soil_mode_learnability import decoded_modes, record, switches

MISSED = 5
"""A stay counts as a missed switch when the judge advances this many steps in a row."""
DIMENSIONS = ("x", "y", "z", "theta")


def carry_switch() -> tuple[float, float, float]:
    """The least load, height and curl at which the filling operator ends the excavation
    (``SoilFillController.finished(0, ·)``: 0.6, 0.12 m, 0.78 rad)."""
    from dipa_cli.operators.scripted_soil import SoilFillController
    from dipa_cli.tasks import load_task

    controller = SoilFillController(load_task("soil_fill"))
    dig = controller._excavation
    return controller.MIN_LOAD, controller.CARRY_Z - dig.HEIGHT_TOLERANCE, dig.carry_angle - dig.ANGLE_TOLERANCE


def operator_actions(task, states, modes):
    """The scripted operator's clean action at each state: with partial automation its manual
    action in the recorded (manual) mode; without, the action of an operator walking its segments
    along the states in order. Also the operator's segment and phase at each state."""
    from dipa_cli.operators.registry import controller_class
    from dipa_cli.operators.scripted import ScriptedOperator

    operator = ScriptedOperator(task)
    pa_task = operator._segments
    rule = controller_class(task.name)(pa_task)
    actions, segments, phases = [], [], []
    if task.partial_automation:
        for s, m in zip(states, modes):
            segments.append(int(m))
            actions.append(operator.manual_action(s, int(m)) if task.is_manual(int(m))
                           else pa_task.auto_action(int(m), s))
    else:
        operator.reset(states[0], rng=np.random.default_rng(0))
        for s in states:
            actions.append(operator.act(s, 0))
            segments.append(operator._segment)
    for s, g in zip(states, segments):
        phases.append(f"{pa_task.modes[g].name}: {rule.phase(g, s)}" if pa_task.is_manual(g) else pa_task.modes[g].name)
    return np.asarray(actions, np.float32), np.asarray(segments), np.asarray(phases)


def evaluations(folder: Path, iteration: int | None):
    found = sorted(folder.glob("*/dipa/evaluations/iter-*/metrics.json"))
    by_run = defaultdict(list)
    for path in found:
        if path.parent.name[len("iter-"):].isdigit():  # the default evaluation only, not _free etc.
            by_run[path.parents[3]].append(path)
    for run, paths in sorted(by_run.items()):
        paths = sorted(paths)
        chosen = [p for p in paths if iteration is None or int(p.parent.name[5:]) == iteration]
        if chosen:
            yield run, chosen[-1]


def test_episodes(metrics_path: Path, scale: np.ndarray):
    import pyarrow.parquet as pq

    from dipa_cli.tasks import load_task

    metrics = json.loads(metrics_path.read_text())
    task = load_task(metrics["task"], **metrics["task_config"])
    table = pq.read_table(metrics_path.parent / "rollouts.parquet").to_pydict()
    key = np.asarray(table["training_seed"]) * 1_000_000 + np.asarray(table["episode"])
    state, action = np.asarray(table["state"], np.float32), np.asarray(table["action"], np.float32)
    mode, judged, step = np.asarray(table["mode"]), np.asarray(table["operator_mode"]), np.asarray(table["step"])
    from dipa_cli.operators.registry import controller_class

    rule = controller_class(task.name)(load_task(task.name, **{**task.config, "partial_automation": True}))
    occupancy = slice(task.index("dump.occupancy.0.0"), task.index("dump.occupancy.0.0") + 25)
    load, z, theta = (task.index(n) for n in ("bucket.load", "bucket.z", "bucket.theta"))
    for r in metrics["per_episode"]:
        rows = np.flatnonzero(key == r["training_seed"] * 1_000_000 + r["episode"])
        rows = rows[np.argsort(step[rows])]
        s, a, m, j = state[rows], action[rows], mode[rows], judged[rows]
        op, segment, phase = operator_actions(task, s, m)
        acting = np.array([task.is_manual(int(x)) for x in m])
        missed = None
        if task.partial_automation:
            advance = (j != m) & (np.r_[task.cycle[0], m[:-1]] == m)
            for t in range(len(m) - MISSED + 1):
                if advance[t:t + MISSED].all():
                    missed = {"from": int(m[t]), "step": t, "phase": phase[t]}
                    break
        wrong = r["first_wrong_switch"]
        fatal = None  # the first switch the rule makes at none of the states before, at and after it
        if task.partial_automation:
            for t in range(1, len(m)):
                if m[t] != m[t - 1] and not any(rule.finished(int(m[t - 1]), s[i])
                                                for i in range(t - 1, min(t + 2, len(m)))):
                    fatal = {"from": int(m[t - 1]), "to": int(m[t]), "step": t, "phase": phase[t - 1]}
                    break
        occupied = np.round(s[:, occupancy].mean(1) * 100)
        drop_starts = [t for t in range(1, len(segment)) if segment[t] == 2 and segment[t - 1] != 2]
        drop_ends = [t for t in range(1, len(segment)) if segment[t - 1] == 2 and segment[t] == 3]
        drops = len(drop_ends)
        drop_starts = drop_starts[:drops]  # a drop still under way at the end is not counted
        added = [occupied[e] - occupied[b] for b, e in zip(drop_starts, drop_ends)]
        yield {
            "method": metrics["method"], "iteration": metrics["iteration"], "run": metrics_path.parents[3].name,
            "training_seed": r["training_seed"], "episode": r["episode"], "success": bool(r["success"]),
            "steps": r["steps"], "max_steps": task.max_steps, "manual_steps": int(acting.sum()),
            "stalled": bool(r["stalled"]), "mode_switches": r["mode_switches"],
            "first_wrong_switch": f"{wrong['from']}->{wrong['to']}" if wrong else "",
            "first_wrong_switch_step": wrong["step"] if wrong else "",
            "first_wrong_switch_phase": phase[wrong["step"] - 1] if wrong else "",
            "first_wrong_switch_not_a_slip": f"{fatal['from']}->{fatal['to']}" if fatal else "",
            "first_wrong_switch_not_a_slip_step": fatal["step"] if fatal else "",
            "first_wrong_switch_not_a_slip_phase": fatal["phase"] if fatal else "",
            "first_missed_switch": f"{missed['from']}" if missed else "",
            "first_missed_switch_step": missed["step"] if missed else "",
            "first_missed_switch_phase": missed["phase"] if missed else "",
            "timed_out": not r["success"] and not r["stalled"] and r["steps"] >= task.max_steps,
            "end_phase": phase[-1], "end_load": round(float(s[-1, load]), 3),
            "end_z": round(float(s[-1, z]), 3), "end_theta": round(float(s[-1, theta]), 3),
            "fullest_excavated_load": round(float(s[segment == 0, load].max(initial=0.0)), 3),
            "drops": drops, "cells_added_per_drop": " ".join(f"{a:.0f}" for a in added),
            "load_at_drop_start": " ".join(f"{float(s[b, load]):.2f}" for b in drop_starts),
            "occupied_cells": int(round(float(s[-1, occupancy].mean()) * 100)),
            "most_occupied_cells": int(round(float(s[:, occupancy].mean(1).max()) * 100)),
            "_error": (a[acting] - op[acting]) / scale, "_phase": phase[acting],
        }


def demonstrations(n: int):
    from dipa_cli.tasks import load_task

    pa, no_pa = load_task("soil_fill"), load_task("soil_fill", partial_automation=False)
    pa_episodes, no_pa_episodes = record(pa, n, 0.0), record(no_pa, n, 0.0)
    manual = np.concatenate([ep.action[np.isin(ep.mode, pa.manual_modes)] for ep in pa_episodes])
    return {True: (pa, pa_episodes), False: (no_pa, no_pa_episodes)}, manual.std(0)


def operator_fills(demos) -> list[str]:
    """Occupied cells after each of the operator's drops (its last one, under way when the episode
    succeeds, not counted), for each demonstration."""
    task, episodes = demos
    first = task.index("dump.occupancy.0.0")
    return ["/".join(f"{ep.state[t, first:first + 25].mean() * 100:.0f}" for t in range(1, len(ep))
                     if ep.mode[t - 1] == 2 and ep.mode[t] == 3) for ep in episodes]


def on_demonstrations(run: Path, iteration: int, demos, scale):
    """Action error and mode decoding of the run's iteration systems on the operator's states."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.learning.checkpoints import load_set
    from dipa_cli.tasks import load_task

    ds = DipaDataset.open(run)
    task = load_task(ds.task_name, **ds.task_config)
    pa_task, episodes = demos[task.partial_automation]
    errors, phases, same, off_switch, steps = [], [], 0, 0, 0
    for system in load_set(run, iteration, task).systems:
        for ep in episodes:
            acting = np.isin(ep.mode, pa_task.manual_modes)
            _, _, phase = operator_actions(pa_task, ep.state, ep.mode)
            errors.append((system.manual_actions(ep.state[acting], ep.mode[acting]) - ep.action[acting]) / scale)
            phases.append(phase[acting])
            if task.partial_automation:
                learned = decoded_modes(system, pa_task, ep.state)
                same += [x[1:] for x in switches(ep.mode)] == [x[1:] for x in switches(learned)]
                at_switch = np.zeros(len(ep.mode), bool)
                for t, _, _ in switches(ep.mode):
                    at_switch[max(t - 1, 0):t + 2] = True
                off_switch += int(((learned != ep.mode) & ~at_switch).sum())
                steps += len(ep.mode)
    return {"_error": np.concatenate(errors), "_phase": np.concatenate(phases),
            "same_switches": same if task.partial_automation else None,
            "episodes": len(episodes) * len(load_set(run, iteration, task).systems),
            "wrong_mode_off_switch": off_switch if task.partial_automation else None, "steps": steps}


def rms(errors) -> str:
    e = np.concatenate(errors) if isinstance(errors, list) else errors
    return ", ".join(f"{v:.2f}" for v in np.sqrt((e ** 2).mean(0))) if len(e) else "–"


def summarize(method, rows, demo_rows):
    n = len(rows)
    failures = [r for r in rows if not r["success"]]
    wrong = Counter(r["first_wrong_switch"] for r in rows if r["first_wrong_switch"])
    wrong_steps = [r["first_wrong_switch_step"] for r in rows if r["first_wrong_switch"]]
    missed = Counter(f"{r['first_missed_switch_phase']}" for r in rows if r["first_missed_switch"])
    ends = Counter(r["end_phase"] for r in failures)
    carry_load, carry_z, carry_theta = carry_switch()
    loaded = [r for r in failures if r["end_phase"].startswith("excavate") and r["end_load"] >= carry_load]
    short = Counter(" and ".join(name for name, below in (("z", r["end_z"] < carry_z),
                                                          ("θ", r["end_theta"] < carry_theta))
                                 if below) or "neither" for r in loaded)
    pa = demo_rows[0]["same_switches"] is not None
    return {
        "method": method, "test episodes": n, "success": f"{sum(r['success'] for r in rows)}/{n}",
        "steps (mean; limit)": f"{np.mean([r['steps'] for r in rows]):.0f}; {rows[0]['max_steps']}",
        "stalled; timed out": f"{sum(r['stalled'] for r in rows)}; {sum(r['timed_out'] for r in rows)}",
        "manual steps": f"{np.mean([r['manual_steps'] for r in rows]):.0f}",
        "drops per episode (≥ 1)": (
            f"{np.mean([r['drops'] for r in rows]):.1f} ({sum(r['drops'] >= 1 for r in rows)}/{n})"),
        "cells added per drop (drops with a load ≥ 0.6 at its start)": (
            f"{np.mean(added):.0f} "
            f"({sum(x >= carry_load for r in rows for x in map(float, r['load_at_drop_start'].split()))}"
            f"/{len(added)})"
            if (added := [float(x) for r in rows for x in r["cells_added_per_drop"].split()]) else "–"),
        "occupied cells at the end, mean (max; 86 needed)": (
            f"{np.mean([r['occupied_cells'] for r in rows]):.0f} ({max(r['most_occupied_cells'] for r in rows)})"),
        "fullest excavated load": f"{np.mean([r['fullest_excavated_load'] for r in rows]):.2f}",
        "first wrong switch (episodes; median step)": (
            (", ".join(f"{k} {v}" for k, v in sorted(wrong.items())) or "none")
            + (f"; {np.median(wrong_steps):.0f}" if wrong_steps else "")) if pa else "– (no PA)",
        "first wrong switch the rule makes at no neighbouring step (episodes; by the operator's phase)": (
            (", ".join(f"{k} {v}" for k, v in Counter(
                r["first_wrong_switch_not_a_slip"] for r in rows
                if r["first_wrong_switch_not_a_slip"]).most_common()) or "none")
            + "; " + (", ".join(f"{k} {v}" for k, v in Counter(
                r["first_wrong_switch_not_a_slip_phase"] for r in rows
                if r["first_wrong_switch_not_a_slip"]).most_common(3)) or "–")
        ) if pa else "– (no PA)",
        "first missed switch, by the operator's phase": (
            ", ".join(f"{k} {v}" for k, v in missed.most_common()) or "none") if pa else "– (no PA)",
        "failures end in": ", ".join(f"{k} {v}" for k, v in ends.most_common(4)),
        "failures ending loaded in the excavation (below the carry switch's)": (
            f"{len(loaded)}/{len(failures)}"
            + (f" ({', '.join(f'{k} {v}' for k, v in short.most_common())})" if loaded else "")),
        "action error, own states (x, y, z, θ)": rms([r["_error"] for r in rows]),
        "action error, operator's states (x, y, z, θ)": rms([d["_error"] for d in demo_rows]),
        "operator's switch sequence on its states": (
            f"{sum(d['same_switches'] for d in demo_rows)}/{sum(d['episodes'] for d in demo_rows)}" if pa else "–"),
        "wrong-mode steps off a switch, operator's states": (
            f"{sum(d['wrong_mode_off_switch'] for d in demo_rows)}/{sum(d['steps'] for d in demo_rows)}"
            if pa else "–"),
    }


def by_phase(method, rows, demo_rows):
    out = []
    for where, source in (("own states", rows), ("operator's states", demo_rows)):
        errors = np.concatenate([r["_error"] for r in source])
        phases = np.concatenate([r["_phase"] for r in source])
        for phase in sorted(set(phases.tolist())):
            e = errors[phases == phase]
            out.append({"method": method, "states": where, "phase": phase, "steps": len(e),
                        **{f"rms_{d}": round(float(v), 3) for d, v in zip(DIMENSIONS, np.sqrt((e ** 2).mean(0)))}})
    return out


def write_csv(path: Path, rows: list[dict]) -> None:
    from dipa_cli.dataset.storage import write_bytes_atomic

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, buffer.getvalue().encode())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--iteration", type=int, help="the evaluation's iteration [default: each run's last]")
    parser.add_argument("--demos", type=int, default=10, help="held-out undisturbed demonstrations")
    parser.add_argument("--csv-dir", type=Path)
    args = parser.parse_args()
    found = {folder: list(evaluations(folder, args.iteration)) for folder in args.folders}
    for folder, runs in found.items():
        if not runs:
            print(f"error: no evaluations under {folder}", file=sys.stderr)
            sys.exit(2)
    demos, scale = demonstrations(args.demos)
    print(f"operator's demonstrations (env seeds 1000…{999 + args.demos}): steps "
          f"{np.mean([len(e) for e in demos[True][1]]):.0f} ± {np.std([len(e) for e in demos[True][1]]):.0f}, "
          f"manual {np.mean([np.isin(e.mode, demos[True][0].manual_modes).sum() for e in demos[True][1]]):.0f}; "
          f"action std on manual steps (x, y, z, θ) {', '.join(f'{v:.3f}' for v in scale)}; occupied cells after "
          f"each drop: {', '.join(operator_fills(demos[True]))}")
    all_episodes, all_summaries, all_phases = [], [], []
    for folder, runs in found.items():
        rows, demo_rows = defaultdict(list), defaultdict(list)
        for run, metrics_path in runs:
            iteration = int(metrics_path.parent.name[5:])
            episodes = list(test_episodes(metrics_path, scale))
            rows[episodes[0]["method"]] += episodes
            demo_rows[episodes[0]["method"]].append(on_demonstrations(run, iteration, demos, scale))
        summaries = [summarize(m, rows[m], demo_rows[m]) for m in rows]
        print(f"\n{folder}, iteration {args.iteration or 'last'}:\n")
        print("| " + " | ".join(summaries[0]) + " |")
        print("|" + "---|" * len(summaries[0]))
        for s in summaries:
            print("| " + " | ".join(str(v) for v in s.values()) + " |")
        for m in rows:
            all_phases += [{"folder": folder.name, **p} for p in by_phase(m, rows[m], demo_rows[m])]
            all_episodes += [{"folder": folder.name, **{k: v for k, v in r.items() if not k.startswith("_")}}
                             for r in rows[m]]
        all_summaries += [{"folder": folder.name, **s} for s in summaries]
    if args.csv_dir:
        args.csv_dir.mkdir(parents=True, exist_ok=True)
        write_csv(args.csv_dir / "episodes.csv", all_episodes)
        write_csv(args.csv_dir / "summary.csv", all_summaries)
        write_csv(args.csv_dir / "action-error-by-phase.csv", all_phases)


if __name__ == "__main__":
    main()
