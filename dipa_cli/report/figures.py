"""The report's figures (matplotlib, PNG), after the paper's Fig. 3 / Fig. 4."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from dipa_cli.report.results import VARIANT_KEYS

METHOD_ORDER = ["dipa", "dipa-minus", "s-dipa-minus", "bcpa", "dart", "bc"]
COLORS = {"dipa": "#d62728", "dipa-minus": "#1f77b4", "s-dipa-minus": "#17becf", "bcpa": "#2ca02c",
          "dart": "#ff7f0e", "bc": "#7f7f7f"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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


def _variant_title(variant: tuple) -> str:
    n, threshold, pace = variant
    parts = []
    if n is not None:
        parts.append(f"N = {n}")
    if threshold is not None:
        parts.append(f"threshold {threshold.upper()}")
    if pace is not None and pace != "paper":
        parts.append(f"{pace} pace")
    return ", ".join(parts) or "all runs"


def success_vs_iteration(runs, path: Path) -> Path | None:
    """Success rate against iteration per method, one panel per variant: the mean over runs
    with its 95 % interval (runs and episodes resampled) as a band, each run a thin line."""
    from dipa_cli.report.intervals import interval

    by_variant = defaultdict(lambda: defaultdict(list))
    for r in runs:
        outcomes = r.outcomes_by_iteration()
        if outcomes:
            by_variant[r.variant()][r.label].append(outcomes)
    if not by_variant:
        return None
    plt = _plt()
    variants = sorted(by_variant, key=lambda v: tuple(str(x) for x in v))
    fig, axes = plt.subplots(1, len(variants), figsize=(4.2 * len(variants), 3.4), squeeze=False, sharey=True)
    for ax, variant in zip(axes[0], variants):
        for i, label in enumerate(_order(by_variant[variant])):
            per_run = by_variant[variant][label]
            iters = sorted(set().union(*per_run))
            color = _color(label, i)
            for run in per_run:
                ks = sorted(run)
                ax.plot(ks, [100 * np.mean(run[k]) for k in ks], color=color, alpha=0.25, lw=0.7)
            cells = [interval([run[k] for run in per_run if k in run], replicates=2000) for k in iters]
            ax.plot(iters, [100 * c.mean for c in cells], marker="o", label=f"{label} (n = {len(per_run)})",
                    color=color)
            ax.fill_between(iters, [100 * c.low for c in cells], [100 * c.high for c in cells], alpha=0.15,
                            color=color)
        ax.set_title(_variant_title(variant))
        ax.set_xlabel("iteration")
        _integer_x(ax)
        ax.set_ylim(-5, 105)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("test success [%]")
    axes[0][-1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def final_success_bars(runs, path: Path, group_key: str, title: str) -> Path | None:
    """Final-iteration success per method, grouped by one task option (N or threshold), among
    the runs that share every other variant option (the comparison the grid was made for)."""
    others = defaultdict(set)
    for r in runs:
        if group_key in r.task_config:
            rest = tuple((k, v) for k, v in zip(VARIANT_KEYS, r.variant()) if k != group_key)
            others[rest].add(r.task_config[group_key])
    if not others:
        return None
    rest, values = max(others.items(), key=lambda kv: len(kv[1]))
    if len(values) < 2:
        return None
    table = defaultdict(lambda: defaultdict(list))
    for r in runs:
        curve = r.success_by_iteration()
        same = tuple((k, v) for k, v in zip(VARIANT_KEYS, r.variant()) if k != group_key) == rest
        if curve and same and group_key in r.task_config:
            table[r.label][r.task_config[group_key]].append(curve[max(curve)] * 100)
    fixed = dict(rest)
    title = f"{title} ({_variant_title((fixed.get('n_objects'), fixed.get('threshold')))})"
    groups = sorted({g for v in table.values() for g in v}, key=str)
    if len(groups) < 2:
        return None
    plt = _plt()
    labels = _order(table)
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(labels) * len(groups) / 2, 3.4))
    width = 0.8 / len(groups)
    for j, g in enumerate(groups):
        means = [np.mean(table[l][g]) if table[l][g] else np.nan for l in labels]
        stds = [np.std(table[l][g]) if table[l][g] else 0 for l in labels]
        ax.bar(np.arange(len(labels)) + j * width, means, width, yerr=stds, capsize=3,
               label=f"{group_key.replace('n_objects', 'N')} = {str(g).upper() if isinstance(g, str) else g}")
    ax.set_xticks(np.arange(len(labels)) + width * (len(groups) - 1) / 2, labels, rotation=20, fontsize=8)
    ax.set_ylabel("final success [%]")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sigma_vs_iteration(runs, path: Path) -> Path | None:
    """trace Σ_k per method (mean over seeds) for the estimated Σ_2, Σ_3, ... (Σ_1 = 0), and the
    share of Σ from wrong mode predictions."""
    by_variant = defaultdict(lambda: defaultdict(list))
    for r in runs:
        if any(e["provenance"].get("source") == "estimate" for e in r.sigma_history):
            by_variant[r.variant()][r.label].append(r.sigma_trace())
    if not by_variant:
        return None
    plt = _plt()
    variants = sorted(by_variant, key=lambda v: tuple(str(x) for x in v))
    fig, axes = plt.subplots(2, len(variants), figsize=(4.2 * len(variants), 5.6), squeeze=False, sharex=True)
    for col, variant in enumerate(variants):
        for i, label in enumerate(_order(by_variant[variant])):
            traces = by_variant[variant][label]
            iters = sorted(set().union(*traces) - {1})
            values = np.array([[t.get(k, (np.nan, np.nan))[0] for k in iters] for t in traces])
            shares = np.array([[t.get(k, (np.nan, np.nan))[1] for k in iters] for t in traces]) * 100
            axes[0][col].plot(iters, np.nanmean(values, 0), marker="o", label=label, color=_color(label, i))
            has_share = ~np.all(np.isnan(shares), axis=0)
            if has_share.any():
                axes[1][col].plot(np.asarray(iters)[has_share], np.nanmean(shares[:, has_share], 0), marker="o",
                                  label=label, color=_color(label, i))
        axes[0][col].set_title(_variant_title(variant))
        axes[0][col].set_yscale("log")
        axes[1][col].set_xlabel("iteration k")
        axes[1][col].set_ylim(-5, 105)
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
            _integer_x(ax)
    axes[0][0].set_ylabel("trace Σ_k")
    axes[1][0].set_ylabel("mode-error share of Σ [%]")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectory_xy(run, rollouts, path: Path, title: str) -> Path | None:
    """One test episode in the XY plane, coloured by the mode the learned system chose."""
    if rollouts is None or rollouts.num_rows == 0:
        return None
    names = run.state_names
    if "gripper.x" not in names or "gripper.y" not in names:
        return None
    plt = _plt()
    seed = rollouts.column("training_seed")[0].as_py()
    episode = rollouts.column("episode").to_numpy()
    rows = np.flatnonzero((episode == episode[0]) & (rollouts.column("training_seed").to_numpy() == seed))
    state = np.asarray(rollouts.column("state").combine_chunks().flatten()).reshape(rollouts.num_rows, -1)[rows]
    mode = rollouts.column("mode").to_numpy()[rows]
    x, y = state[:, names.index("gripper.x")], state[:, names.index("gripper.y")]
    fig, ax = plt.subplots(figsize=(4.6, 3.8))
    ax.plot(x, y, color="0.7", lw=0.8, zorder=1)
    for m in run.modes:
        sel = mode == m["id"]
        ax.scatter(x[sel], y[sel], s=9, label=f"{m['id']} {m['name']}", zorder=2)
    ax.set_xlabel("gripper X")
    ax.set_ylabel("gripper Y")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
