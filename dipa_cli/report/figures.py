"""The report's figures (matplotlib, PNG), after the paper's Fig. 3 / Fig. 4."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from dipa_cli.report.results import task_type

METHOD_ORDER = ["dipa", "dipa-minus", "s-dipa-minus", "bcpa", "dart", "bc", "hg-dipa", "hg-dipa-disturbed"]
COLORS = {"dipa": "#d62728", "dipa-minus": "#1f77b4", "s-dipa-minus": "#17becf", "bcpa": "#2ca02c",
          "dart": "#ff7f0e", "bc": "#7f7f7f", "hg-dipa": "#9467bd", "hg-dipa-disturbed": "#8c564b"}


MIN_FONT_SIZE = 9
"""Points; the smallest text of any figure (read at print size)."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "legend.fontsize": MIN_FONT_SIZE, "xtick.labelsize": MIN_FONT_SIZE,
                         "ytick.labelsize": MIN_FONT_SIZE, "axes.titlesize": 10})
    return plt


def _save(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG and close it."""
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def _legend_below(fig, axes) -> None:
    """One legend for the whole figure, below its panels: every labelled line or patch of any
    panel once (a method plotted only in some panels still gets its entry)."""
    handles: dict[str, object] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(len(handles), 4),
                   frameon=False)
        rows = -(-len(handles) // 4)
        fig.tight_layout(rect=(0, min(0.45, 0.07 * rows * 3.4 / fig.get_figheight()), 1, 1))
    else:
        fig.tight_layout()


def _x_to_data(ax, xs) -> None:
    """The x-axis over the iterations plotted and no further."""
    if len(xs):
        ax.set_xlim(min(xs) - 0.25, max(xs) + 0.25)


def _scale_to_range(ax) -> None:
    """A log y-axis where the plotted values span more than a decade, else a linear one; ticks
    as plain numbers (0.3, not 3×10⁻¹)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    values = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax.get_lines()] or [np.zeros(0)])
    values = values[np.isfinite(values) & (values > 0)]
    if len(values) and values.max() > 10 * values.min():
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_minor_formatter(NullFormatter())
    else:
        ax.yaxis.set_major_locator(MaxNLocator(5, steps=[1, 2, 5, 10]))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.3g}"))


def _integer_x(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def method_rank(label: str) -> int:
    """Position of a method label (``dipa``, ``dipa (predicted)``) in the paper's order."""
    base = label.split(" ")[0]
    return METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER)


def _order(labels):
    return sorted(labels, key=lambda label: (method_rank(label), label))


def _color(label: str, i: int = 0):
    base = label.split(" ")[0]
    return COLORS.get(base) if " " not in label else f"C{(i + 3) % 10}"


def _by_variant(runs, record):
    """Variant → method label → ``record`` of each run (runs whose record is None left out),
    each variant's title, and the variants in the order of their panels."""
    by_variant, titles = defaultdict(lambda: defaultdict(list)), {}
    for r in runs:
        value = record(r)
        if value is not None:
            by_variant[r.variant()][r.label].append(value)
            titles.setdefault(r.variant(), r.variant_title())
    return by_variant, titles, sorted(by_variant, key=lambda v: tuple(str(x) for x in v))


def success_vs_iteration(runs, path: Path) -> Path | None:
    """Success rate against iteration per method, one panel per variant: the mean over runs
    with its 95 % interval (runs and episodes resampled) as a band, each run a thin line."""
    from dipa_cli.report.intervals import interval

    by_variant, titles, variants = _by_variant(runs, lambda r: r.outcomes_by_iteration() or None)
    stopped, _, _ = _by_variant(runs, lambda r: r.incomplete if r.outcomes_by_iteration() else None)
    if not by_variant:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(variants), figsize=(4.2 * len(variants), 3.6), squeeze=False, sharey=True)
    for ax, variant in zip(axes[0], variants):
        all_iters: set[int] = set()
        for i, label in enumerate(_order(by_variant[variant])):
            per_run = by_variant[variant][label]
            iters = sorted(set().union(*per_run))
            color = _color(label, i)
            incomplete = stopped[variant][label]
            for run, cut in zip(per_run, incomplete):  # a run stopped early: dashed
                ks = sorted(run)
                ax.plot(ks, [100 * np.mean(run[k]) for k in ks], color=color, alpha=0.25, lw=0.7,
                        ls="--" if cut else "-")
            cells = [interval([run[k] for run in per_run if k in run], replicates=2000) for k in iters]
            note = f" ({sum(incomplete)} of {len(per_run)} runs incomplete†)" if any(incomplete) else ""
            ax.plot(iters, [100 * c.mean for c in cells], marker="o", label=label + note, color=color)
            all_iters.update(iters)
            ax.fill_between(iters, [100 * c.low for c in cells], [100 * c.high for c in cells], alpha=0.15,
                            color=color)
        ax.set_title(titles[variant])
        ax.set_xlabel("iteration")
        _integer_x(ax)
        _x_to_data(ax, sorted(all_iters))
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("test success [%]")
    _legend_below(fig, axes[0])
    return _save(fig, path)


def final_success_bars(runs, path: Path, group_key: str, title: str) -> Path | None:
    """Final-iteration success per method, grouped by one task option (N or threshold), among
    the runs that share every other variant option (the comparison the grid was made for): the
    mean over runs with its 95 % interval as the error bar."""
    from dipa_cli.report.intervals import interval

    others = defaultdict(set)
    for r in runs:
        if group_key in r.task_config:
            rest = tuple((k, v) for k, v in r.variant_options().items() if k != group_key)
            others[rest].add(r.task_config[group_key])
    if not others:
        return None
    rest, values = max(others.items(), key=lambda kv: len(kv[1]))
    if len(values) < 2:
        return None
    table = defaultdict(lambda: defaultdict(list))
    for r in runs:
        outcomes = r.outcomes_by_iteration()
        same = tuple((k, v) for k, v in r.variant_options().items() if k != group_key) == rest
        if outcomes and same and group_key in r.task_config:
            table[r.label][r.task_config[group_key]].append(outcomes[max(outcomes)])
    fixed = dict(rest)
    title = f"{title} ({task_type(runs[0].task).variant_title(fixed)})"
    groups = sorted({g for v in table.values() for g in v}, key=str)
    if len(groups) < 2:
        return None
    plt = _plt()
    labels = _order(table)
    fig, ax = plt.subplots(figsize=(max(4.5, 1.2 + 1.1 * len(labels) * len(groups) / 2), 3.6))
    width = 0.8 / len(groups)
    for j, g in enumerate(groups):
        cells = [interval(table[label][g], replicates=2000) if table[label][g] else None for label in labels]
        means = [100 * c.mean if c else np.nan for c in cells]
        errors = np.array([[100 * (c.mean - c.low), 100 * (c.high - c.mean)] if c else [0, 0] for c in cells]).T
        ax.bar(np.arange(len(labels)) + j * width, means, width, yerr=errors, capsize=3,
               label=f"{group_key.replace('n_objects', 'N')} = {str(g).upper() if isinstance(g, str) else g}")
    ax.set_xticks(np.arange(len(labels)) + width * (len(groups) - 1) / 2, labels, rotation=20)
    ax.set_ylabel("final success [%] (95 % interval)")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def sigma_vs_iteration(runs, path: Path) -> Path | None:
    """Σ_k per method (mean over runs) for the estimated Σ_2, Σ_3, ... (Σ_1 = 0): one row per
    unit of the action dimensions (the sum of their variances, cm² apart from rad²), and a row
    with the share of Σ from wrong mode predictions."""
    by_variant, titles, variants = _by_variant(runs, lambda r: r.sigma_by_unit() if any(
        e["provenance"].get("source") == "estimate" for e in r.sigma_history) else None)
    if not by_variant:
        return None
    units = list(dict.fromkeys(u for cells in by_variant.values() for traces in cells.values() for t in traces
                               for per_unit in t.values() for u in per_unit[0]))
    plt = _plt()
    rows = len(units) + 1
    fig, axes = plt.subplots(rows, len(variants), figsize=(4.2 * len(variants), 0.6 + 2.3 * rows), squeeze=False,
                             sharex="col")
    for col, variant in enumerate(variants):
        plotted: set[int] = set()
        for i, label in enumerate(_order(by_variant[variant])):
            traces = by_variant[variant][label]
            iters = sorted(set().union(*traces) - {1})
            plotted.update(iters)
            for row, unit in enumerate(units):
                values = np.array([[t[k][0].get(unit, np.nan) if k in t else np.nan for k in iters] for t in traces])
                if not np.all(np.isnan(values)):
                    axes[row][col].plot(iters, np.nanmean(values, 0), marker="o", label=label, color=_color(label, i))
            shares = np.array([[t[k][1] if k in t else np.nan for k in iters] for t in traces]) * 100
            has_share = ~np.all(np.isnan(shares), axis=0)
            if has_share.any():
                axes[-1][col].plot(np.asarray(iters)[has_share], np.nanmean(shares[:, has_share], 0), marker="o",
                                   label=label, color=_color(label, i))
        axes[0][col].set_title(titles[variant])
        for row in range(len(units)):
            _scale_to_range(axes[row][col])
        axes[-1][col].set_xlabel("iteration k")
        axes[-1][col].set_ylim(-5, 105)
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
            _integer_x(ax)
            _x_to_data(ax, sorted(plotted))
    for row, unit in enumerate(units):
        axes[row][0].set_ylabel(f"Σ_k [{unit}²]" if unit else "Σ_k")
    axes[-1][0].set_ylabel("mode-error share [%]")
    _legend_below(fig, axes.ravel())
    return _save(fig, path)


def _episode_arrays(rollouts, training_seed: int, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """(state, mode) of one stored test episode."""
    seeds, episodes = rollouts.column("training_seed").to_numpy(), rollouts.column("episode").to_numpy()
    rows = np.flatnonzero((seeds == training_seed) & (episodes == episode))
    rows = rows[np.argsort(rollouts.column("step").to_numpy()[rows], kind="stable")]
    state = np.asarray(rollouts.column("state").combine_chunks().flatten()).reshape(rollouts.num_rows, -1)[rows]
    return state, rollouts.column("mode").to_numpy()[rows]


def mode_timeline(panels, modes: list[dict], path: Path, title: str) -> Path | None:
    """The mode the learned system chose against the step, one panel per (caption, rollouts,
    training seed, episode) — the same test episode under several methods (paper Fig. 3(e))."""
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.2, 1.3 + 1.25 * len(panels)), squeeze=False, sharex=True)
    for ax, (caption, label, rollouts, seed, episode) in zip(axes[:, 0], panels):
        _, mode = _episode_arrays(rollouts, seed, episode)
        ax.step(np.arange(len(mode)), mode, where="post", color=_color(label), lw=1.5)
        ax.set_yticks([m["id"] for m in modes], [f"{m['id']} {m['name']}" for m in modes])
        ax.set_ylim(-0.5, len(modes) - 0.5)
        ax.set_title(caption, fontsize=MIN_FONT_SIZE, loc="left")
        ax.grid(alpha=0.3)
    axes[-1][0].set_xlabel("step")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def trajectory_planes(run, episodes, path: Path, title: str, geometry: dict) -> Path | None:
    """Test episodes of one run in the XY and the XZ plane, coloured by the mode the learned
    system chose, over the task's areas and threshold line. ``episodes``: (caption, rollouts,
    training seed, episode); ``geometry``: ``areas`` {name: ((x0, x1, y0, y1), colour)},
    ``threshold_x``, ``unit`` of the positions."""
    names = run.state_names
    if not episodes or not all(f"gripper.{a}" in names for a in "xyz"):
        return None
    plt = _plt()
    unit = f" [{geometry['unit']}]" if geometry.get("unit") else ""
    fig, axes = plt.subplots(len(episodes), 2, figsize=(9.0, 3.4 * len(episodes)), squeeze=False)
    for row, (caption, rollouts, seed, episode) in zip(axes, episodes):
        state, mode = _episode_arrays(rollouts, seed, episode)
        for ax, vertical in zip(row, "yz"):
            x, v = state[:, names.index("gripper.x")], state[:, names.index(f"gripper.{vertical}")]
            if vertical == "y":
                for name, ((x0, x1, y0, y1), colour) in geometry["areas"].items():
                    ax.add_patch(_rectangle((x0, y0), x1 - x0, y1 - y0, colour, name))
            else:  # the areas lie on the floor, z = 0
                for name, ((x0, x1, _, _), colour) in geometry["areas"].items():
                    ax.plot([x0, x1], [0, 0], color="0.3" if colour == "white" else colour, lw=5,
                            solid_capstyle="butt", label=name, zorder=0)
            if geometry.get("threshold_x") is not None:
                ax.axvline(geometry["threshold_x"], color="k", ls=":", lw=1, label="threshold")
            ax.plot(x, v, color="0.6", lw=0.8, zorder=1, label="path")
            for m in run.modes:
                sel = mode == m["id"]
                ax.scatter(x[sel], v[sel], s=9, label=f"{m['id']} {m['name']}", zorder=2)
            ax.set_xlabel(f"gripper.x{unit}")
            ax.set_ylabel(f"gripper.{vertical}{unit}")
            ax.set_title(f"{caption}, {'XY' if vertical == 'y' else 'XZ'}", fontsize=MIN_FONT_SIZE)
            ax.grid(alpha=0.3)
            if vertical == "y":
                ax.set_aspect("equal", adjustable="datalim")
    axes[0][1].legend(fontsize=MIN_FONT_SIZE, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _rectangle(corner, width, height, colour, name):
    from matplotlib.patches import Rectangle

    return Rectangle(corner, width, height, facecolor=colour, edgecolor="0.3", alpha=0.35 if colour != "white" else 1,
                     lw=1, label=name, zorder=0)


def sigma_per_dimension(groups, path: Path) -> Path | None:
    """The last estimated Σ of each action dimension as a standard deviation: per method and
    variant the mean over runs (bar) and each run (dot). ``groups``: [(label, variant title,
    [per-dimension records of each run])]. Panels of one unit share their y-scale."""
    if not groups:
        return None
    plt = _plt()
    dims = groups[0][2][0]
    units = [d["unit"] or "" for d in dims]
    fig, axes = plt.subplots(1, len(dims), figsize=(1.6 + 2.2 * len(dims) * max(1, len(groups) / 4), 3.6),
                             squeeze=False)
    one_variant = len({variant for _, variant, _ in groups}) == 1
    top: dict[str, float] = {}
    for i, (ax, dim) in enumerate(zip(axes[0], dims)):
        for j, (label, _, per_run) in enumerate(groups):
            stds = [np.sqrt(max(run[i]["variance"], 0.0)) for run in per_run]
            ax.bar(j, np.sqrt(np.mean([run[i]["variance"] for run in per_run])), 0.7, color=_color(label, j),
                   alpha=0.5)
            ax.scatter(np.full(len(stds), j), stds, color="k", s=10, zorder=3)
            top[units[i]] = max(top.get(units[i], 0.0), max(stds))
        ax.set_xticks(range(len(groups)), [label if one_variant else f"{label}\n{variant}"
                                           for label, variant, _ in groups], rotation=30, ha="right")
        ax.set_title(dim["name"], fontsize=9)
        ax.set_ylabel(f"σ per step [{units[i]}]" if units[i] else "σ per step")
        ax.grid(alpha=0.3, axis="y")
    for ax, unit in zip(axes[0], units):
        ax.set_ylim(0, 1.1 * top[unit] or 1)
    if one_variant:
        fig.suptitle(groups[0][1], fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def pdf_of_figures(path: Path, made: list[tuple[str, Path]], title: str, intro: str) -> None:
    """A PDF of the report's figures, one an A4 page under its caption, after a page with the
    title and the introduction (the report without a browser to print its HTML)."""
    import textwrap

    from matplotlib.backends.backend_pdf import PdfPages

    plt = _plt()
    with PdfPages(path) as pdf:
        fig = plt.figure(figsize=(8.27, 11.69))
        fig.text(0.08, 0.94, title, fontsize=16, va="top")
        fig.text(0.08, 0.9, textwrap.fill(intro, 95), fontsize=MIN_FONT_SIZE, va="top")
        pdf.savefig(fig)
        plt.close(fig)
        for caption, png in made:
            fig = plt.figure(figsize=(8.27, 11.69))
            fig.text(0.08, 0.96, textwrap.fill(caption, 95), fontsize=MIN_FONT_SIZE + 1, va="top")
            ax = fig.add_axes((0.05, 0.05, 0.9, 0.85))
            ax.imshow(plt.imread(png))
            ax.set_axis_off()
            pdf.savefig(fig)
            plt.close(fig)
