"""Which stored test episodes the report draws, and the task geometry drawn under them."""

from __future__ import annotations

from dipa_cli.report import figures
from dipa_cli.report.results import RunResult, load_rollouts, task_type

ABLATIONS = ("dipa-minus", "s-dipa-minus", "bcpa")
"""Methods with partial automation whose mode timelines stand beside DIPA's (paper Fig. 3(e))."""


def _largest_n(runs: list[RunResult]) -> int:
    return max((r.task_config.get("n_objects") or 0) for r in runs)


def _final(run: RunResult):
    """(evaluation name, per-episode records, rollouts) of a run's final evaluation, or None."""
    final = run.final_evaluation()
    if final is None:
        return None
    rollouts = load_rollouts(run, final[0])
    if rollouts is None or rollouts.num_rows == 0:
        return None
    return final[0], final[1], rollouts


def _with_rollouts(runs: list[RunResult]) -> list[RunResult]:
    """Runs under partial automation with a final evaluation, at the largest N present (where
    the paper shows its trajectories)."""
    found = [r for r in runs if len(r.modes) > 1 and r.final_evaluation() is not None]
    if not found:
        return []
    largest = _largest_n(found)
    return [r for r in found if (r.task_config.get("n_objects") or 0) == largest]


def trajectory_figure(runs: list[RunResult], path):
    """The first successful and the first failed test episode of DIPA's final evaluations (else
    of the first method's), runs taken in seed order, in XY and XZ; (caption, figure path) or None."""
    candidates = _with_rollouts(runs)
    if not candidates:
        return None
    label = "dipa" if any(r.label == "dipa" for r in candidates) else candidates[0].label
    mine = sorted((r for r in candidates if r.label == label and r.variant() == candidates[0].variant()),
                  key=lambda r: (r.seed is None, r.seed, r.name))
    chosen: dict[bool, tuple] = {}
    for run in mine:
        final = _final(run)
        for e in final[1]["per_episode"] if final else []:
            if e["success"] not in chosen:
                chosen[e["success"]] = (run, final, e)
    if not chosen:
        return None
    panels = []
    for wanted, word in ((True, "first success"), (False, "first failure")):
        if wanted in chosen:
            run, final, e = chosen[wanted]
            panels.append((f"{word}: seed {e['training_seed']}, episode {e['episode']}, {e['steps']} steps",
                           final[2], e["training_seed"], e["episode"]))
    first = mine[0]
    iterations = sorted({final[1]["iteration"] for _, final, _ in chosen.values()})
    fig = figures.trajectory_planes(first, panels, path, f"{label}, {first.variant_title()}, "
                                    f"final iteration {', '.join(map(str, iterations))}", geometry(first))
    if fig is None:
        return None
    caption = (f"Test trajectories of {label} ({first.variant_title()}): the first successful "
               f"and the first failed episode of its final evaluations in XY and XZ, coloured by the mode chosen, "
               f"over the white and blue areas and the threshold line — {'; '.join(p[0] for p in panels)} — cf. "
               f"paper Fig. 3(d)")
    missing = [word for wanted, word in ((True, "successful"), (False, "failed")) if wanted not in chosen]
    if missing:
        caption += f" (no {missing[0]} episode in them)"
    return caption, fig


def timeline_figure(runs: list[RunResult], path):
    """The mode against the step of DIPA and of an ablation in the same test episode (same
    training seed, hence the same test seed and environment seed), preferring an episode DIPA
    solved and the ablation failed; (caption, figure path) or None."""
    candidates = _with_rollouts(runs)
    pairs = []
    for dipa in sorted((r for r in candidates if r.label == "dipa"), key=lambda r: (r.seed is None, r.seed, r.name)):
        for rank, method in enumerate(ABLATIONS):
            for other in (r for r in candidates if r.label == method and r.variant() == dipa.variant()
                          and r.seed == dipa.seed):
                pair = _shared_episode(dipa, other)
                if pair is not None:
                    mine, theirs = pair[0]
                    # DIPA solved and the ablation failed, else the ablation failed, else any
                    pairs.append(((not (mine["success"] and not theirs["success"]), theirs["success"], rank),
                                  dipa, other, pair))
    if not pairs:
        return None
    _, dipa, other, pair = min(pairs, key=lambda p: p[0])
    return _timeline(dipa, other, *pair, path)


def _shared_episode(dipa: RunResult, other: RunResult):
    a, b = _final(dipa), _final(other)
    if a is None or b is None:
        return None
    theirs = {(e["training_seed"], e["episode"], e.get("env_seed")): e for e in b[1]["per_episode"]}
    shared = [(e, theirs[key]) for e in a[1]["per_episode"]
              if (key := (e["training_seed"], e["episode"], e.get("env_seed"))) in theirs]
    if not shared:
        return None
    ranked = sorted(shared, key=lambda pair: (not (pair[0]["success"] and not pair[1]["success"]),
                                              pair[1]["success"]))
    return ranked[0], a, b


def _timeline(dipa, other, episodes, a, b, path):
    mine, theirs = episodes
    word = {True: "succeeded", False: "failed"}
    panels = [(f"{run.label}: {word[e['success']]} in {e['steps']} steps, {e['mode_switches']} mode switches",
               run.label, final[2], e["training_seed"], e["episode"])
              for run, e, final in ((dipa, mine, a), (other, theirs, b))]
    title = (f"test episode {mine['episode']} of training seed {mine['training_seed']} (environment seed "
             f"{mine.get('env_seed', '-')}), final iterations {a[1]['iteration']} and {b[1]['iteration']}")
    fig = figures.mode_timeline(panels, dipa.modes, path, title)
    caption = (f"Modes chosen along test episode {mine['episode']} of training seed {mine['training_seed']} (the "
               f"same test seed) by {dipa.label} ({word[mine['success']]}) and {other.label} "
               f"({word[theirs['success']]}), {dipa.variant_title()} — cf. paper Fig. 3(e)")
    return caption, fig


def geometry(run: RunResult) -> dict:
    """The areas, threshold line and position unit of a run's task (pick-and-place only; other
    tasks get bare axes)."""
    return task_type(run.task).drawing(run.task_config)
