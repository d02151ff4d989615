"""``write_report``: a Markdown and a self-contained HTML report of an experiment or a dataset.

    dipa report datasets/pick_place-study --out reports/pick_place
"""

from __future__ import annotations

import base64
import html
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.methods import LEGACY_SIGMA_MASKS, canonical_sigma_mask
from dipa_cli.operators import tlx
from dipa_cli.report import claims, episodes, figures, intervals, provenance
from dipa_cli.report.results import RunResult, load_results, operator_manual_steps
from dipa_cli.report.tables import count


def _episode_interval(rs: list[RunResult], value, decoding: str = "constrained", scale: float = 100,
                      digits: int = 0) -> str:
    """Mean over runs of ``value(episode record)`` in each run's final evaluation, with its 95 %
    interval (runs and episodes resampled) and n."""
    per_run = []
    for r in rs:
        final = r.final_evaluation(decoding)
        if final is not None and final[1]["per_episode"]:
            per_run.append([float(value(e)) for e in final[1]["per_episode"]])
    if not per_run:
        return "-"
    iv = intervals.interval(per_run)
    f = f"{{:.{digits}f}}"
    return (f"{f.format(iv.mean * scale)} [{f.format(iv.low * scale)}, {f.format(iv.high * scale)}] "
            f"({count(iv.runs, 'run')}, {count(iv.episodes, 'episode')})")


def _success_interval(rs: list[RunResult], decoding: str = "constrained") -> str:
    """Mean final success over runs with its 95 % interval (runs and episodes resampled) and n."""
    return _episode_interval(rs, lambda e: e["success"], decoding)


def report_cells(runs: list[RunResult], record=lambda r: r) -> list[tuple[str, str, list]]:
    """(method, variant, ``record`` of each of its runs) per cell of the report, in its order:
    by variant, then in the paper's order of methods; runs whose record is None are left out."""
    groups = defaultdict(list)
    for r in runs:
        value = record(r)
        if value is not None:
            groups[(r.label, r.variant_title())].append(value)
    return [(label, variant, groups[(label, variant)])
            for label, variant in sorted(groups, key=lambda k: (k[1], figures.method_rank(k[0]), k[0]))]


def runs_cell(rs: list[RunResult]) -> str:
    """The number of runs, and of them those stopped before their study's last iteration."""
    stopped = [r for r in rs if r.incomplete]
    if not stopped:
        return str(len(rs))
    at = sorted({f"k = {r.last_iteration or 0} of {r.planned_iterations}" for r in stopped})
    return f"{len(rs)}, {len(stopped)} incomplete† ({'; '.join(at)})"


def incomplete_note(runs: list[RunResult]) -> str:
    """A sentence on the runs stopped before their last iteration, or nothing."""
    stopped = [r for r in runs if r.incomplete]
    if not stopped:
        return ""
    return (f"† Incomplete: {count(len(stopped), 'run')} of {len(runs)} stopped before the last iteration their "
            f"study asked for; their final success is that of their last evaluated iteration, so a cell that "
            f"holds them compares other iterations than the rest. Resume the study (the same `dipa run`) to "
            f"complete them.")


def zero_success_notes(runs: list[RunResult]) -> list[str]:
    """A sentence for each cell whose final test episodes all failed: how they ended (the stall
    rule, the step limit), after how many steps, in which modes, and whether after a wrong switch,
    from its runs' final evaluations and rollouts."""
    notes = []
    for label, variant, rs in report_cells(runs):
        finals = [(r, r.final_evaluation()[1]) for r in rs if r.final_evaluation() is not None]
        tests = [e for _, m in finals for e in m["per_episode"]]
        if not tests or any(e["success"] for e in tests):
            continue
        stalled = [e["steps"] for e in tests if e.get("stalled")]
        limit = [e["steps"] for e in tests if not e.get("stalled")]
        rule = "/".join(str(n) for n in sorted({m.get("stall_steps") for _, m in finals if m.get("stall_steps")}))
        ends = []
        if stalled:
            ends.append(f"{len(stalled)} stopped by the stall rule (standing still for {rule or 'some'} steps) "
                        f"after {np.mean(stalled):.0f} steps on average")
        if limit:
            ends.append(f"{len(limit)} ran to the step limit ({'/'.join(map(str, sorted(set(limit))))} steps)"
                        + (f" without standing still for {rule} steps" if rule else ""))
        where = ""
        if any(len(r.modes) > 1 for r, _ in finals):  # a method with modes: where its failures got stuck
            modes: dict[str, int] = {}
            for r, _ in finals:
                for mode, n in r.failed_final_modes().items():
                    modes[mode] = modes.get(mode, 0) + n
            wrong = sum(m.get("failed_with_wrong_switch", 0) for _, m in finals)
            ended = ", ".join(f"{mode} {n}" for mode, n in sorted(modes.items(), key=lambda kv: -kv[1]))
            where = f"; they ended in mode {ended or '-'}, {wrong or 'none'} after a wrong mode switch"
        iterations = "/".join(str(k) for k in sorted({m["iteration"] for _, m in finals}))
        notes.append(f"{label} ({variant}) at 0 %: all {len(tests)} test episodes of iteration {iterations} failed: "
                     f"{' and '.join(ends)}{where}.")
    return notes


def summary_rows(runs: list[RunResult]) -> list[list[str]]:
    rows = []
    for label, variant, rs in report_cells(runs):
        finals, free, failed, failed_wrong = [], [], 0, 0
        stuck: dict[str, int] = {}
        for r in rs:
            curve = r.success_by_iteration()
            if curve:
                finals.append(curve[max(curve)] * 100)
                last = [m for m in r.evaluations_with() if m["iteration"] == max(curve)][0]
                failed += last.get("failed_episodes", 0)
                failed_wrong += last.get("failed_with_wrong_switch", 0)
                for mode, n in r.failed_final_modes().items():
                    stuck[mode] = stuck.get(mode, 0) + n
            free_curve = r.success_by_iteration("free")
            if free_curve:
                free.append(free_curve[max(free_curve)] * 100)
        masks = sorted({canonical_sigma_mask(e["provenance"].get("mask")) or "-" for r in rs for e in r.sigma_history
                        if e["provenance"].get("source") == "estimate"}) or ["-"]
        frames = np.mean([sum(e["length"] for e in r.episodes) for r in rs])
        wall = np.mean([sum(r.timing.values()) for r in rs]) if any(r.timing for r in rs) else None
        rows.append([label, variant, runs_cell(rs), _success_interval(rs),
                     _success_interval(rs, "free") if free else "-",
                     f"{np.mean([r.manual_steps_per_episode() for r in rs]):.0f}",
                     _episode_interval(rs, lambda e: e["mode_switches"], scale=1, digits=1),
                     _episode_interval(rs, lambda e: e["first_wrong_switch"] is not None),
                     f"{failed_wrong}/{failed}" if finals else "-",
                     ", ".join(f"{m} {n}" for m, n in sorted(stuck.items(), key=lambda kv: -kv[1])) or "-",
                     ", ".join(masks), f"{frames:.0f}", "-" if wall is None else f"{wall:.0f}"])
    return rows


SUMMARY_HEADER = ["method", "variant", "runs", "final success % [95 % interval]",
                  "free decoding %", "manual steps/ep",
                  "test mode switches per episode [95 % interval]", "episodes with a wrong switch % [95 % interval]",
                  "failures with a wrong switch",
                  "failures ended in mode",
                  "Σ mask", "frames/run", "wall s/run"]


def _md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _html_table(header, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<div class='wide'><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>"


DEMONSTRATION_HEADER = ["method", "variant", "operator", "runs", "test success % [95 % interval]",
                        "manual steps per demonstration [95 % interval]",
                        "mode switches per demonstration [95 % interval]",
                        "a person's demonstration time s [95 % interval]",
                        "takeover steps per takeover episode [95 % interval]"]


TLX_HEADER = ["NASA-TLX ratings", "raw TLX 0-100 [95 % interval]", *(f"{title} [95 % interval]"
                                                                     for title, *_ in tlx.SCALES.values())]


def _demonstration_cell(per_run: list[list[float]], digits: int, counted: str = "episodes", n: bool = True) -> str:
    per_run = [values for values in per_run if values]
    if not per_run:
        return "-"
    iv = intervals.interval(per_run, replicates=2000)
    f = f"{{:.{digits}f}}"
    return f"{f.format(iv.mean)} [{f.format(iv.low)}, {f.format(iv.high)}]" + (
        f" ({count(iv.runs, 'run')}, {iv.episodes} {counted.removesuffix('s') if iv.episodes == 1 else counted})"
        if n else "")


def _tlx_cells(rs: list[RunResult], operator: str | None) -> list[str]:
    """The TLX columns of a row: the number of ratings, the raw TLX with its interval and n, each
    scale with its interval (mean over runs of each run's mean rating; runs and ratings resampled)."""
    per_run = [[w["ratings"] for w in r.workload if operator is None or w["operator"]["id"] == operator] for r in rs]
    count = sum(map(len, per_run))
    if count == 1:  # one rating: its values, no interval
        [ratings] = [ratings for run in per_run for ratings in run]
        return ["1", f"{tlx.raw_tlx(ratings):.1f} (1 rating)", *(str(ratings[scale]) for scale in tlx.SCALES)]
    raw = _demonstration_cell([[tlx.raw_tlx(ratings) for ratings in run] for run in per_run], 1, "ratings")
    scales = [_demonstration_cell([[ratings[scale] for ratings in run] for run in per_run], 0, n=False)
              for scale in tlx.SCALES]
    return [str(count), raw, *scales]


def demonstration_table(runs: list[RunResult]) -> tuple[list[str], list[list[str]]]:
    """After the paper's TABLE III: per method and variant the final test success and, per
    collected episode, the operator's manual steps (in a takeover episode those it gave during
    its takeovers), mode switches and wall time, and for takeover methods the steps the operator
    acted on per takeover episode. With human operators, also one row per operator id, over the
    episodes that operator demonstrated (test success only where one operator demonstrated the
    whole run); where people rated their workload (``dipa collect --tlx``), the NASA-TLX columns
    of the user study: the raw TLX and each of its six scales, 0-100."""
    rated = any(r.workload for r in runs)
    rows = []
    for label, variant, rs in report_cells(runs):
        operators = sorted({e["operator"]["id"] for r in rs for e in r.episodes if e["operator"]["kind"] == "human"})
        for operator in [None, *operators]:
            def mine(e, operator=operator):
                return operator is None or (e["operator"]["kind"] == "human" and e["operator"]["id"] == operator)
            chosen = [r for r in rs if any(mine(e) for e in r.episodes)]
            alone = [r for r in chosen if all(mine(e) for e in r.episodes)]
            figures_of = (("manual steps", operator_manual_steps, 0),
                          ("mode switches", lambda e: e["mode_switches"], 1),
                          ("time", lambda e: e.get("duration_s") if e["operator"]["kind"] == "human" else None, 2),
                          ("takeover steps", lambda e: e["takeover"]["steps"] if "takeover" in e else None, 0))
            cells = [_demonstration_cell([[float(value(e)) for e in r.episodes
                                           if mine(e) and value(e) is not None] for r in chosen], digits)
                     for _, value, digits in figures_of]
            rows.append([label, variant, "all" if operator is None else operator, runs_cell(chosen),
                         _success_interval(alone) if alone else "-", *cells,
                         *(_tlx_cells(chosen, operator) if rated else [])])
    return DEMONSTRATION_HEADER + (TLX_HEADER if rated else []), rows


def _sigma_rows(runs: list[RunResult]) -> list[list[str]]:
    rows = []
    for label, variant, traces in report_cells(runs, RunResult.sigma_by_unit):
        iters = sorted(set().union(*traces))
        cells = []
        for k in iters:
            vals = [t[k] for t in traces if k in t]
            units = list(dict.fromkeys(u for v in vals for u in v[0]))
            sums = ", ".join(f"{np.mean([v[0][u] for v in vals if u in v[0]]):.3g}" + (f" {u}²" if u else "")
                             for u in units)
            shares = [v[1] for v in vals if not np.isnan(v[1])]
            slips = [v[2] for v in vals if not np.isnan(v[2])]
            brackets = ([f"{np.mean(shares) * 100:.0f}%"] if shares else []) + (
                [f"slips {np.mean(slips) * 100:.0f}%"] if slips else [])
            cells.append(sums + (f" ({', '.join(brackets)})" if brackets else ""))
        rows.append([label, variant] + cells)
    return rows


def _dimension_groups(runs: list[RunResult]) -> list[tuple[str, str, list[list[dict]]]]:
    """(method, variant, each run's last estimated Σ per action dimension) in the paper's order;
    runs whose Σ provenance has no per-dimension record (written before it was kept) are left out."""
    return report_cells(runs, lambda r: r.final_sigma_per_dimension() or None)


def _dimension_table(runs: list[RunResult]) -> tuple[list[str], list[list[str]]]:
    """The last estimated Σ per action dimension as a standard deviation in the action's unit:
    the root of the mean variance over runs, with the 95 % interval over runs (the root of the
    variance's interval; one run gives a point)."""
    groups = _dimension_groups(runs)
    if not groups:
        return [], []
    dims = groups[0][2][0]
    header = ["method", "variant", "runs"] + [f"{d['name']} σ" + (f" [{d['unit']}]" if d["unit"] else "")
                                              for d in dims]
    rows = []
    for label, variant, per_run in groups:
        cells = []
        for i in range(len(dims)):
            iv = intervals.interval([[max(run[i]["variance"], 0.0)] for run in per_run], replicates=2000)
            root = [np.sqrt(max(v, 0.0)) for v in (iv.mean, iv.low, iv.high)]
            cells.append(f"{root[0]:.3g}" if len(per_run) == 1 else f"{root[0]:.3g} [{root[1]:.3g}, {root[2]:.3g}]")
        rows.append([label, variant, str(len(per_run))] + cells)
    return header, rows


def check_report_folder(out: Path) -> None:
    """Refuse a report folder that is a file or holds anything but a report: a report is written
    into a new folder, an empty one, or one a report was written into before (it has ``report.md``);
    never into ``/``, a system folder or a folder of other files."""
    if out.exists() and not out.is_dir():
        raise DipaError(f"--out {out} is a file; name a folder for the report")
    if out.is_dir() and not (out / "report.md").is_file() and any(out.iterdir()):
        raise DipaError(f"--out {out} holds files and no report.md: it is not a report folder; name a new or "
                        f"empty folder")


def write_report(path: str | Path, out: str | Path | None = None, pdf: bool = False) -> dict[str, Path]:
    """Write ``report.md``, ``report.html`` and ``figures/*.png`` for the runs under ``path``
    (into ``out``; by default ``path/report``, or ``path/dipa/report`` when ``path`` is a dataset),
    and with ``pdf`` ``report.pdf`` (``write_pdf``)."""
    path = Path(path)
    runs, info = load_results(path)
    settings = provenance.settings_rows(info.get("experiment"), path)
    if out is None:  # inside a dataset, beside its evaluations, where the manifest expects notes
        out = path / "dipa" / "report" if (path / "meta" / "dipa.json").exists() else path / "report"
    out = Path(out)
    check_report_folder(out)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)

    made: list[tuple[str, Path]] = []

    def add(title, fig):
        if fig is not None:
            made.append((title, fig))

    add("Test success against iteration (mean over runs, 95 % interval band, thin lines per run, dashed where a "
        "run stopped before its last iteration) — cf. paper "
        "Fig. 3(b) / 4(b)",
        figures.success_vs_iteration(runs, fig_dir / "success_vs_iteration.png"))
    add("Final success per method at each N", figures.final_success_bars(
        runs, fig_dir / "success_by_n.png", "n_objects", "final-iteration success by N"))
    add("Threshold comparison X_L / X_M / X_S — cf. paper Fig. 3(c)", figures.final_success_bars(
        runs, fig_dir / "success_by_threshold.png", "threshold", "final-iteration success by threshold"))
    add("Disturbance level Σ_k per unit of the action dimensions (the sum of their variances, cm² apart from "
        "rad²) and its mode-error share — cf. paper Fig. 3(f) / 4(c)",
        figures.sigma_vs_iteration(runs, fig_dir / "sigma_vs_iteration.png"))
    add(*episodes.trajectory_figure(runs, fig_dir / "trajectories.png") or (None, None))
    add(*episodes.timeline_figure(runs, fig_dir / "mode_timeline.png") or (None, None))
    add("Last estimated Σ per action dimension as σ per step: mean over runs (bar) and each run (dot); panels "
        "of one unit share their y-scale",
        figures.sigma_per_dimension(_dimension_groups(runs), fig_dir / "sigma_per_dimension.png"))

    rows = summary_rows(runs)
    max_iter = max((len(r.sigma_history) for r in runs), default=1)
    sigma_header = ["method", "variant"] + [f"Σ_{k}" for k in range(1, max_iter + 1)]
    sigma_rows = _sigma_rows(runs)
    timing_text = _timing_text(info.get("timing", []), runs)
    title = f"dipa report: {path.name}"
    dimension_header, dimension_rows = _dimension_table(runs)
    intro = (f"{count(len(runs), 'run')} from `{path}`. Success rates are over the stored test episodes of the "
             f"final iteration's policies: the mean over runs, with a 95 % bootstrap interval that resamples "
             f"runs and the test episodes within them. Σ cells give the sum of Σ_k's variances over the action "
             f"dimensions of each unit (cm² and rad² apart) and, in brackets, the share of it that comes from "
             f"steps with a wrong mode prediction and the share carried by timing slips (a wrong mode one step "
             f"before or after a demonstrated switch). "
             f"A quantity measured once per run (a Σ) has a studentized bootstrap interval over runs. "
             f"A comparison of two cells that share run seeds and test episodes is decided paired, by the "
             f"interval of the mean per-seed difference, the unpaired one beside it; success cells all at 0 % or "
             f"all at 100 % are untestable. Every run's values and every test episode's outcome are in "
             f"tables/per_run.csv and tables/per_episode.csv.")
    if any(e["provenance"].get("mask") in LEGACY_SIGMA_MASKS for r in runs for e in r.sigma_history):
        intro += (" Some Σ were recorded under the old mask names 'union' and 'predicted'; they are shown as "
                  "union-recorded and predicted-recorded, which compare with the recorded action (the "
                  "automatic one on automatic steps), not the paper's estimator predicted-manual.")
    if incomplete_note(runs):
        intro += " " + incomplete_note(runs)
    for note in zero_success_notes(runs):
        intro += " " + note
    if any(r.workload for r in runs):
        intro += (" NASA-TLX ratings are the workload people reported after collecting (`dipa collect --tlx`): "
                  "each scale from 0 (very low; for performance: perfect) to 100 (very high; failure), the raw TLX "
                  "their mean; the interval resamples runs and the ratings within them.")
    dimension_caption = "Last estimated Σ per action dimension, σ per step [95 % interval over runs]"

    preregistered = provenance.preregistered_comparisons(info.get("protocol"), path)
    verdicts = [v for v in claims.decide(runs, preregistered[1] if preregistered else None)
                if v.comparison is not None]
    verdict_rows = claims.verdict_rows(verdicts)
    claims_caption = (f"Pre-registered comparisons ({preregistered[0]})" if preregistered else
                      f"Pre-registered comparisons ({claims.RESULTS_DOC.get(runs[0].task, 'none')})")
    tables = [("Summary", SUMMARY_HEADER, rows),
              ("Demonstration burden and test success (cf. paper TABLE III)", *demonstration_table(runs)),
              (claims_caption, claims.VERDICT_HEADER, verdict_rows),
              ("Test success per iteration, mean [95 % interval]", *iteration_table(runs)),
              *burden_tables(runs),
              ("Disturbance level per iteration", sigma_header,
               [r + ["-"] * (len(sigma_header) - len(r)) for r in sigma_rows]),
              (dimension_caption, dimension_header, dimension_rows),
              ("Settings of the study (experiment.json)", provenance.SETTINGS_HEADER, settings)]
    tables = [(caption, header, body) for caption, header, body in tables if body]
    made_with = f"Made with dipa {provenance.dipa_version()}, git commit {provenance.git_commit()}."
    protocol = provenance.protocol_lines(info.get("protocol"), info.get("experiment"), path)
    md = [f"# {title}", "", intro, "", made_with, ""] + [line for p in protocol for line in (p, "")]
    if timing_text:
        md += [timing_text, ""]
    for caption, header, body in tables:
        md += [f"## {caption}", "", _md_table(header, body), ""]
    for caption, fig in made:
        md += [f"## {caption}", "", f"![{caption}](figures/{fig.name})", ""]
    write_bytes_atomic(out / "report.md", "\n".join(md).encode())

    page = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
            f"<style>{STYLE}</style></head><body>",
            f"<h1>{html.escape(title)}</h1><p>{html.escape(intro)}</p><p>{html.escape(made_with)}</p>",
            *(f"<p>{html.escape(p)}</p>" for p in protocol),
            f"<p>{html.escape(timing_text)}</p>" if timing_text else ""]
    for caption, header, body in tables:
        page += [_html_heading(caption), _html_table(header, body)]
    for caption, fig in made:
        data = base64.b64encode(fig.read_bytes()).decode()
        page.append(f"<div class='figure'>{_html_heading(caption)}<img alt='{html.escape(caption)}' "
                    f"src='data:image/png;base64,{data}'></div>")
    page.append("</body></html>")
    write_bytes_atomic(out / "report.html", "".join(page).encode())
    write_tables(out, tables)
    write_run_values(out / "tables", runs)
    written = {"markdown": out / "report.md", "html": out / "report.html", "figures": fig_dir,
               "tables": out / "tables"}
    if pdf and (printed := write_pdf(out / "report.html", out / "report.pdf", made, title, intro)):
        written["pdf"] = printed
    return written


STYLE = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;font-size:15px}"
         "table{border-collapse:collapse;font-size:12px;width:100%;table-layout:fixed}"
         "td,th{border:1px solid #ccc;padding:2px 4px;overflow-wrap:break-word;vertical-align:top}"
         "th{background:#f3f3f3;font-weight:600}h2{font-size:1.2em;margin:1.5em 0 .2em}"
         "p.caption{margin:0 0 .6em;font-size:13px;color:#333}img{max-width:100%;height:auto}"
         ".wide{overflow-x:auto;max-width:100%}"
         "@page{size:A4;margin:15mm}@media print{body{max-width:none;margin:0;font-size:11px}h2{break-after:avoid}"
         ".figure,tr{break-inside:avoid}}")
"""Tables take the page's width in equal columns and wrap their cells (a long word too) rather
than overflow it."""

SHORT_HEADINGS = [("Summary", "Summary"), ("Demonstration burden", "Demonstration burden"),
                  ("Pre-registered comparisons", "Pre-registered comparisons"),
                  ("Test success per iteration", "Test success per iteration"),
                  ("Operator's manual steps", "Operator's manual steps per iteration"),
                  ("Takeover steps", "Takeover steps per iteration"),
                  ("Disturbance level per iteration", "Disturbance per iteration"),
                  ("Last estimated Σ per action dimension", "Σ per action dimension"),
                  ("Settings of the study", "Settings"),
                  ("Test success against iteration", "Test success per iteration"),
                  ("Final success per method at each N", "Final success by N"),
                  ("Threshold comparison", "Final success by threshold"),
                  ("Disturbance level Σ_k", "Disturbance Σ_k per iteration"),
                  ("Test trajectories", "Test trajectories"), ("Modes chosen along", "Modes along a test episode")]
"""Caption → the short heading the HTML and the PDF show above it (Markdown keeps the caption)."""


def _html_heading(caption: str) -> str:
    heading = next((short for start, short in SHORT_HEADINGS if caption.startswith(start)), caption)
    rest = "" if heading == caption else f"<p class='caption'>{html.escape(caption)}</p>"
    return f"<h2>{html.escape(heading)}</h2>{rest}"


CHROMIUM = ("chromium", "chromium-browser", "google-chrome")


def _print_with(browser: str, page: Path, pdf: Path, profile: str, seconds: float = 180) -> bool:
    """Print ``page`` to ``pdf`` with headless Chromium; True once a whole PDF is written. Its
    processes run in a session of their own and are ended together: Chromium now and then
    stays up after writing the file."""
    import os
    import signal
    import subprocess
    import time

    process = subprocess.Popen([browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                                "--disable-crash-reporter", f"--user-data-dir={profile}", "--no-pdf-header-footer",
                                f"--print-to-pdf={pdf}", page.resolve().as_uri()],
                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)

    def whole() -> bool:
        with open(pdf, "rb") as f:
            f.seek(max(0, os.path.getsize(pdf) - 64))
            return b"%%EOF" in f.read()

    deadline = time.monotonic() + seconds
    try:
        while process.poll() is None and time.monotonic() < deadline and not whole():
            time.sleep(0.2)
        if process.poll() is None:
            time.sleep(0.5)  # the file ends with %%EOF: let the browser close it
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    return whole()


def write_pdf(page: Path, pdf: Path, made: list[tuple[str, Path]], title: str, intro: str) -> Path | None:
    """``page`` printed to ``pdf`` by headless Chromium where there is one; else the figures,
    one a page, by matplotlib. Returns ``pdf``, or None when neither could write it."""
    import os
    import shutil
    import subprocess
    import tempfile

    browser = next((found for name in CHROMIUM if (found := shutil.which(name))), None)
    fd, tmp = tempfile.mkstemp(dir=pdf.parent, prefix=f".{pdf.name}.", suffix=".tmp")
    os.close(fd)
    try:
        if browser is not None:
            with tempfile.TemporaryDirectory() as profile:
                printed = _print_with(browser, page, Path(tmp), profile)
            if not printed:
                browser = None
        if browser is None:
            figures.pdf_of_figures(Path(tmp), made, title, intro)
        os.chmod(tmp, 0o644)
        os.replace(tmp, pdf)
        return pdf
    except (OSError, subprocess.SubprocessError):
        return None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _timing_text(timing: list[dict], runs: list[RunResult]) -> str:
    """The study's time: the wall time of the invocations that ended (each records its own), and
    the worker time of every step of every invocation, from the runs' own step records (a step
    records its time as it ends, so invocations stopped before their end count too)."""
    recorded = {step: sum(r.timing.get(step, 0.0) for r in runs) for step in dict.fromkeys(
        step for r in runs for step in r.timing)}
    if not timing and not recorded:
        return ""
    parts = []
    if timing:
        wall = sum(t["wall_seconds"] for t in timing)
        parts.append(f"`dipa run`: {wall:.0f} s wall over {count(len(timing), 'invocation')} that ended, on "
                     f"{timing[-1]['workers']} workers.")
    if recorded:
        ended = sum(sum(t["step_seconds"].values()) for t in timing)
        total = sum(recorded.values())
        parts.append(f"Worker time of every step, from the runs' step records: {total:.0f} s ("
                     + ", ".join(f"{k} {v:.0f} s" for k, v in recorded.items()) + ")"
                     + (f", {total - ended:.0f} s of it in invocations stopped before their end (their wall time "
                        f"is not recorded)" if total - ended > 1 else "") + ".")
    return " ".join(parts)


def iteration_table(runs: list[RunResult]) -> tuple[list[str], list[list[str]]]:
    """Per method and variant, each iteration's test success: mean over runs [95 % interval]."""
    return _per_iteration(report_cells(runs, lambda r: r.outcomes_by_iteration() or None), scale=100)


def _per_iteration(groups, scale: float) -> tuple[list[str], list[list[str]]]:
    """Rows of ``report_cells`` groups whose runs give iteration → per-episode values: each
    iteration's mean over runs [95 % interval, runs and episodes resampled], times ``scale``."""
    iterations = sorted({k for _, _, per_run in groups for run in per_run for k in run})
    rows = []
    for label, variant, per_run in groups:
        cells = []
        for k in iterations:
            values = [run[k] for run in per_run if k in run]
            if not values:
                cells.append("-")
                continue
            iv = intervals.interval(values, replicates=2000)
            fewer = f" ({count(len(values), 'run')})" if len(values) < len(per_run) else ""
            cells.append(f"{iv.mean * scale:.0f} [{iv.low * scale:.0f}, {iv.high * scale:.0f}]{fewer}")
        rows.append([label, variant, str(len(per_run))] + cells)
    return ["method", "variant", "runs"] + [f"k = {k}" for k in iterations], rows


def burden_tables(runs: list[RunResult]) -> list[tuple[str, list[str], list[list[str]]]]:
    """With takeover runs among ``runs``, the operator's burden by iteration: its manual steps
    per episode for every method, and the takeover steps of the takeover methods."""
    if not any("takeover" in e for r in runs for e in r.episodes):
        return []
    return [("Operator's manual steps per episode by iteration, mean [95 % interval]",
             *burden_table(runs, RunResult.operator_manual_steps_by_iteration)),
            ("Takeover steps per takeover episode by iteration, mean [95 % interval]",
             *burden_table(runs, RunResult.takeover_steps_by_iteration))]


def burden_table(runs: list[RunResult], by_iteration) -> tuple[list[str], list[list[str]]]:
    """Per method and variant, each iteration's ``by_iteration(run)`` figures per episode: mean
    over runs [95 % interval, runs and episodes resampled]; no rows when no run has any."""
    return _per_iteration(report_cells(runs, lambda r: by_iteration(r) or None), scale=1)


def write_tables(out: Path, tables: list[tuple[str, list[str], list[list[str]]]]) -> None:
    """Every table of the report as ``tables/<name>.csv`` and all of them in ``tables/tables.json``."""
    import csv
    import io
    import re

    folder = out / "tables"
    folder.mkdir(parents=True, exist_ok=True)
    record = {}
    for caption, header, body in tables:
        name = re.sub(r"[^a-z0-9]+", "-", caption.lower().split(",")[0].split("(")[0]).strip("-")
        text = io.StringIO()
        csv.writer(text).writerows([header, *body])
        write_bytes_atomic(folder / f"{name}.csv", text.getvalue().encode())
        record[name] = {"caption": caption, "header": header, "rows": body}
    write_bytes_atomic(folder / "tables.json", dumps_json(record))


PER_RUN_HEADER = ["run", "method", "task", "variant", "task configuration", "seed", "iterations completed",
                  "final test episodes", "final successes", "final success", "final Σ (position)"]
PER_EPISODE_HEADER = ["run", "method", "variant", "seed", "evaluation", "iteration", "decoding", "training seed",
                      "episode", "env seed", "success", "steps", "mode switches", "first wrong switch step",
                      "first wrong switch from", "first wrong switch to"]


def per_run_rows(runs: list[RunResult]) -> list[list]:
    """One row a run: its cell, seed, the last iteration whose policies were evaluated, and the
    values the comparisons read (the final evaluation's successes, the last Σ over the position
    actions; empty where the run has none), in full precision."""
    rows = []
    for r in runs:
        final = r.final_evaluation()
        outcomes = claims.final_successes(r) or []
        sigma = claims.final_sigma_level(r)
        rows.append([r.name, r.label, r.task, r.variant_title(),
                     json.dumps(r.task_config, sort_keys=True), "" if r.seed is None else r.seed,
                     final[1]["iteration"] if final else "", len(outcomes) if final else "",
                     int(sum(outcomes)) if final else "", repr(float(np.mean(outcomes))) if outcomes else "",
                     repr(sigma[0]) if sigma else ""])
    return rows


def per_episode_rows(runs: list[RunResult]) -> list[list]:
    """One row a test episode of every stored evaluation of every run, with its outcome and the
    first switch the task's judge would not have made (modes by name)."""
    rows = []
    for r in runs:
        mode_name = {i: m["name"] for i, m in enumerate(r.modes)}
        for name, metrics in sorted(r.evaluations.items()):
            for e in metrics["per_episode"]:
                wrong = e.get("first_wrong_switch") or {}
                rows.append([r.name, r.label, r.variant_title(), "" if r.seed is None else r.seed,
                             name, metrics["iteration"],
                             "constrained" if metrics.get("constrained_decoding", True) else "free",
                             e.get("training_seed", ""), e.get("episode", ""), e.get("env_seed", ""),
                             int(e["success"]), e.get("steps", ""), e.get("mode_switches", ""),
                             wrong.get("step", ""), mode_name.get(wrong.get("from"), wrong.get("from", "")),
                             mode_name.get(wrong.get("to"), wrong.get("to", ""))])
    return rows


def write_run_values(folder: Path, runs: list[RunResult]) -> None:
    """``per_run.csv`` and ``per_episode.csv``: the values every interval and verdict of the
    report is computed from, so that anybody can compute them again."""
    import csv
    import io

    folder.mkdir(parents=True, exist_ok=True)
    for name, header, rows in (("per_run", PER_RUN_HEADER, per_run_rows(runs)),
                               ("per_episode", PER_EPISODE_HEADER, per_episode_rows(runs))):
        text = io.StringIO()
        csv.writer(text).writerows([header, *rows])
        write_bytes_atomic(folder / f"{name}.csv", text.getvalue().encode())
