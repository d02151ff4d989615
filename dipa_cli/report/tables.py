"""Plain-text tables of what a dataset holds (no torch, no plotting)."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np

from dipa_cli.methods import canonical_sigma_mask, recorded_or_decoding


def _is_number(cell: str) -> bool:
    try:
        float(cell.rstrip("%").replace("±", "").split()[0])
        return True
    except (ValueError, IndexError):
        return False


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``1 run``, ``3 runs``."""
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def format_table(header: list[str], rows: list[list]) -> str:
    """A plain-text table; columns whose cells are all numbers are right-aligned."""
    body = [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    numeric = [bool(body) and all(_is_number(r[i]) or r[i] == "-" for r in body) for i in range(len(header))]
    line = lambda r: "  ".join(c.rjust(w) if num else c.ljust(w)  # noqa: E731
                               for c, w, num in zip(r, widths, numeric)).rstrip()
    return "\n".join([line(header), "  ".join("-" * w for w in widths)] + [line(r) for r in body])


def format_vector(values) -> str:
    values = np.asarray(values, np.float64)
    if values.ndim == 2:
        return "diag " + format_vector(np.diag(values))
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def format_sigma(entry: dict) -> str:
    sigma = np.asarray(entry["sigma"], np.float64)
    diag = np.diag(sigma) if entry["full_covariance"] else sigma
    return "[" + ", ".join(f"{v:.3g}" for v in diag) + "]" + (" (full)" if entry["full_covariance"] else "")


def dataset_summary(ds) -> str:
    per_iter = defaultdict(list)
    for e in ds.episodes_meta:
        per_iter[e["iteration"]].append(e)
    takeover = any("takeover" in e for e in ds.episodes_meta)
    rows = []
    for it in sorted(per_iter):
        eps = per_iter[it]
        frames = sum(e["length"] for e in eps)
        manual = sum(e["manual_steps"] for e in eps)
        ops = Counter(f"{e['operator']['kind']}:{e['operator']['id']}" for e in eps)
        taken = [e["takeover"]["steps"] for e in eps if "takeover" in e]
        rows.append([it, len(eps), frames, manual, *([sum(taken) if taken else "-"] if takeover else []),
                     f"{sum(e['success'] for e in eps) / len(eps):.0%}",
                     f"{np.mean([e['mode_switches'] for e in eps]):.1f}",
                     ", ".join(f"{k}×{v}" for k, v in sorted(ops.items()))])
    modes = ", ".join(f"{m['id']} {m['name']} ({'manual' if m['manual'] else 'auto'})" for m in ds.modes)
    head = [
        f"dataset   {ds.root}",
        f"task      {ds.task_name}  {ds.task_config}",
        f"method    {ds.method or '-'}",
        f"robot     {ds.robot_type or '-'}",
        f"modes     {modes}; cycle {' → '.join(map(str, ds.cycle))}",
        f"state     {len(ds.state_names)} dims: {', '.join(ds.state_names)}",
        f"          scene: {', '.join(ds.environment_state_names) or 'none'} (observation.environment_state; "
        f"the robot's, the rest, in observation.state)",
        f"action    {len(ds.action_names)} dims: {', '.join(ds.action_names)}",
        f"totals    {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps",
        *(["cameras   " + ", ".join(f"{key} {ds.camera_shape(key)[1]}×{ds.camera_shape(key)[0]}"
                                     for key in ds.video_keys) + f" ({ds.camera_codec or 'no file yet'})"]
          if ds.video_keys else []),
        "",
    ]
    episodes = format_table(["iteration", "episodes", "frames", "manual steps",
                             *(["takeover steps"] if takeover else []), "success", "switches/ep", "operators"],
                            rows) if rows else "(no episodes yet)"
    sigma_rows = []
    for s in ds.sigma_history:
        p = s["provenance"]
        estimated = p.get("source") == "estimate"
        wrong = p.get("wrong_modes")
        sigma_rows.append([s["iteration"], format_sigma(s), p.get("source", "-"), p.get("method", "-"),
                           canonical_sigma_mask(p.get("mask")) or "-", p.get("steps", "-"), p.get("estimate", "-"),
                           recorded_or_decoding(p) if estimated else "-",
                           f"{wrong['wrong']} ({wrong['timing_slips']}, {wrong['away_from_switch']})"
                           if isinstance(wrong, dict) and wrong else "-"])
    sigma = format_table(["Σ for iter", "Σ (variance per action dim)", "source", "method", "mask", "steps", "estimate",
                          "o^R decoding", "wrong-mode steps (timing slips, away from a switch)"], sigma_rows)
    return "\n".join(head) + episodes + "\n\n" + sigma + (f"\n\n{workload_summary(ds.workload)}" if ds.workload else "")


def workload_summary(workload: list[dict]) -> str:
    """The NASA-TLX ratings per iteration and operator: how many, over how many episodes, and
    the mean raw TLX and scales (0-100)."""
    from dipa_cli.operators.tlx import SCALES, raw_tlx

    groups = defaultdict(list)
    for entry in workload:
        groups[(entry["iteration"], entry["operator"]["id"])].append(entry)
    rows = [[iteration, operator, len(entries), sum(e["episodes"] for e in entries),
             f"{np.mean([raw_tlx(e['ratings']) for e in entries]):.1f}",
             *(f"{np.mean([e['ratings'][scale] for e in entries]):.0f}" for scale in SCALES)]
            for (iteration, operator), entries in sorted(groups.items())]
    return format_table(["NASA-TLX for iter", "operator", "ratings", "episodes", "raw TLX",
                         *(title for title, *_ in SCALES.values())], rows)
