"""Which o^R decodings of DIPA's Σ see mode errors away from a demonstrated switch, and how their
Σ compare with DIPA(-)'s, on the runs of ``dipa run`` experiments.

    python benchmarks/or_variants.py /work/orvariants-data/study --csv docs/results/or_variants.csv

For every DIPA run (dataset) and iteration k with a checkpoint set, Σ_{k+1} is estimated again
(nothing is written to the datasets) with each o^R decoding (``methods.OR_DECODINGS``):

- in-sample, with the run's own iteration-k systems on its iteration-k episodes;
- held-out (``--held-out-iterations``), by fold systems trained once per fold on the other
  episodes (``learning.crossfit.train_fold_systems``, in a temporary folder) and scored with
  every decoding.

Each row: the scored (seed, step) pairs, the wrong-mode steps (o^R ≠ o*) split into timing slips,
other steps within one step of a switch and steps away from any switch, the recorded episodes
with at least one step away from a switch, trace Σ of the estimate and DIPA(-)'s trace Σ on
the same systems and steps; beside it, what iteration k's policies did when they drove
(``dipa/evaluations/iter-k/metrics.json``): test episodes, those with a wrong switch, failures
and failures after a wrong switch. The printed table sums the rows over runs and iterations.

``--rollouts-csv`` also writes, per evaluation, what the learned system's modes were when it
drove, against the judge's (the scripted operator's choice in each visited state, from the
system's mode): test steps, steps in another mode than the judge's, and per episode the longest
run of consecutive such steps, split by success and failure (``--rollouts-only``: only this).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

import numpy as np

from dipa_cli.dataset import DipaDataset, paths
from dipa_cli.learning.checkpoints import load_set
from dipa_cli.learning.crossfit import crossfit_estimate, train_fold_systems
from dipa_cli.learning.disturbance import predicted_modes_on_data, switch_diagnostics, update_disturbance
from dipa_cli.loop.steps import _training_config_of, dataset_task_and_method
from dipa_cli.methods import OR_DECODINGS

COLUMNS = ["run", "iteration", "estimate", "or_decoding", "scored_steps", "wrong_mode_steps", "timing_slips",
           "near_switch", "away_from_switch", "wrong_mode_steps_in_S", "mode_error_share", "episodes_scored",
           "episodes_with_away_steps", "trace_sigma",
           "trace_sigma_dipa_minus", "test_episodes", "test_episodes_with_wrong_switch", "test_failures",
           "test_failures_with_wrong_switch"]


def episodes_with_away_steps(scored: list[tuple[object, object]], decoding: str) -> int:
    """(system, episode) pairs whose decoded o^R is wrong somewhere more than one step from a switch."""
    count = 0
    for system, ep in scored:
        demo, _ = ep.operator_labels()
        predicted = predicted_modes_on_data(system.mode_probs(ep.state), ep.mode, system.cycle, decoding)
        distance, _ = switch_diagnostics(demo, predicted)
        count += bool(((predicted != demo) & ((distance > 1) | (distance < 0))).any())
    return count


def evaluation_columns(root: Path, k: int) -> dict:
    path = root / "dipa" / "evaluations" / f"iter-{k:03d}" / "metrics.json"
    if not path.exists():
        return {}
    m = paths.read_json(path)
    return {"test_episodes": m["episodes"], "test_episodes_with_wrong_switch": m["episodes_with_wrong_switch"],
            "test_failures": m["failed_episodes"], "test_failures_with_wrong_switch": m["failed_with_wrong_switch"]}


ROLLOUT_COLUMNS = ["run", "iteration", "test_episodes", "test_steps", "steps_off_the_judges_mode", "failures",
                   "failures_off_for_more_than_1_step", "failures_off_for_more_than_10_steps",
                   "median_longest_off_run_in_failures", "successes", "successes_off_for_more_than_1_step"]


def longest_run(flags: np.ndarray) -> int:
    best = current = 0
    for flag in flags:
        current = current + 1 if flag else 0
        best = max(best, current)
    return best


def rollout_rows(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    rows = []
    for metrics_path in sorted((root / "dipa" / "evaluations").glob("iter-*/metrics.json")):
        if metrics_path.parent.name.endswith("_free"):
            continue
        m = paths.read_json(metrics_path)
        table = pq.read_table(metrics_path.parent / "rollouts.parquet",
                              columns=["training_seed", "episode", "mode", "operator_mode"])
        seed, episode, mode, judged = (table.column(c).to_numpy() for c in
                                       ("training_seed", "episode", "mode", "operator_mode"))
        longest = {True: [], False: []}
        for e in m["per_episode"]:
            rows_of = (seed == e["training_seed"]) & (episode == e["episode"])
            longest[bool(e["success"])].append(longest_run(mode[rows_of] != judged[rows_of]))
        failed, succeeded = np.array(longest[False]), np.array(longest[True])
        rows.append({"run": root.name, "iteration": m["iteration"], "test_episodes": m["episodes"],
                     "test_steps": len(mode), "steps_off_the_judges_mode": int((mode != judged).sum()),
                     "failures": len(failed), "failures_off_for_more_than_1_step": int((failed > 1).sum()),
                     "failures_off_for_more_than_10_steps": int((failed > 10).sum()),
                     "median_longest_off_run_in_failures": float(np.median(failed)) if len(failed) else "",
                     "successes": len(succeeded), "successes_off_for_more_than_1_step": int((succeeded > 1).sum())})
    return rows


def rollout_summary(rows: list[dict]) -> str:
    total = {c: sum(r[c] for r in rows) for c in ROLLOUT_COLUMNS[2:8]}
    successes = sum(r["successes"] for r in rows)
    off_successes = sum(r["successes_off_for_more_than_1_step"] for r in rows)
    return (f"When they drove ({len(rows)} evaluations, {total['test_episodes']} test episodes, "
            f"{total['test_steps']} steps): {total['steps_off_the_judges_mode']} steps in another mode than the "
            f"judge's; of {total['failures']} failures, {total['failures_off_for_more_than_1_step']} had a run of "
            f"more than 1 step off the judge's mode and {total['failures_off_for_more_than_10_steps']} of more than "
            f"10; of {successes} successes, {off_successes} more than 1.")


def row(run: str, k: int, estimate_kind: str, decoding: str, est, episodes: int, away_episodes: int,
        evaluation: dict) -> dict:
    wrong = est.wrong_modes
    return {"run": run, "iteration": k, "estimate": estimate_kind, "or_decoding": decoding,
            "scored_steps": wrong["steps"], "wrong_mode_steps": wrong["wrong"], "timing_slips": wrong["timing_slips"],
            "near_switch": wrong["near_switch"], "away_from_switch": wrong["away_from_switch"],
            "wrong_mode_steps_in_S": est.mode_error_steps, "mode_error_share": est.share(est.mode_error_part),
            "episodes_scored": episodes, "episodes_with_away_steps": away_episodes,
            "trace_sigma": est.trace(), "trace_sigma_dipa_minus": est.provenance["dipa_minus"]["trace"],
            **evaluation}


def run_rows(root: Path, held_out_iterations: set[int] | None, folds: int) -> list[dict]:
    ds = DipaDataset.open(root)
    task, method = dataset_task_and_method(ds, None)
    if method.name != "dipa":
        return []
    rows = []
    for k in ds.iterations:
        try:
            policy_set = load_set(ds.root, k, task)
        except Exception as err:  # an iteration not trained yet
            print(f"{root.name} iter {k}: skipped ({err})", file=sys.stderr)
            continue
        systems = list(policy_set.systems)
        episodes = ds.episodes([k])
        evaluation = evaluation_columns(root, k)
        recorded = next((e for e in ds.sigma_history if e["iteration"] == k + 1), None)
        for decoding in OR_DECODINGS:
            est = update_disturbance(systems, episodes, task, method, decoding=decoding)
            if decoding == "demonstrated-previous" and recorded is not None:
                # the run's own Σ_{k+1} was estimated so: the same numbers again, up to the
                # rounding of the BLAS thread count (measured: 2e-8 relative)
                np.testing.assert_allclose(est.sigma, recorded["sigma"], rtol=1e-6)
            away = episodes_with_away_steps([(s, ep) for s in systems for ep in episodes], decoding)
            rows.append(row(root.name, k, "in-sample", decoding, est, len(systems) * len(episodes), away, evaluation))
        if held_out_iterations is not None and k not in held_out_iterations:
            continue
        with tempfile.TemporaryDirectory(prefix="or-variants-") as tmp:
            everything = ds.episodes(range(1, k + 1))
            fitted = train_fold_systems(everything, task, method, _training_config_of(systems[0]), Path(tmp),
                                        seeds=policy_set.seeds, folds=folds, score_iteration=k)
            scored = [(system, everything[i]) for per_fold in fitted.systems
                      for system, held in zip(per_fold, fitted.fold_positions) for i in held]
            for decoding in OR_DECODINGS:
                est = crossfit_estimate(fitted, task, method, decoding=decoding)
                away = episodes_with_away_steps(scored, decoding)
                rows.append(row(root.name, k, "held-out", decoding, est, len(scored), away, evaluation))
        print(f"{root.name} iter {k}: done", file=sys.stderr, flush=True)
    return rows


def summary(rows: list[dict]) -> str:
    keys = sorted({(r["estimate"], r["or_decoding"]) for r in rows},
                  key=lambda kd: (kd[0] != "in-sample", OR_DECODINGS.index(kd[1])))
    lines = ["| estimate | o^R decoding | cells | scored steps | wrong-mode steps | timing slips | near a switch | "
             "away from a switch | recorded episodes with a step away | "
             "share of trace Σ from wrong modes (mean [max]) | "
             "trace Σ / DIPA(-)'s (mean [min, max]) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for estimate_kind, decoding in keys:
        chosen = [r for r in rows if (r["estimate"], r["or_decoding"]) == (estimate_kind, decoding)]
        total = {c: sum(r[c] for r in chosen) for c in ("scored_steps", "wrong_mode_steps", "timing_slips",
                                                         "near_switch", "away_from_switch", "episodes_scored",
                                                         "episodes_with_away_steps")}
        share = np.array([r["mode_error_share"] for r in chosen])
        ratio = np.array([r["trace_sigma"] / r["trace_sigma_dipa_minus"] for r in chosen])
        lines.append(f"| {estimate_kind} | {decoding} | {len(chosen)} | {total['scored_steps']} | "
                     f"{total['wrong_mode_steps']} | {total['timing_slips']} | {total['near_switch']} | "
                     f"{total['away_from_switch']} | {total['episodes_with_away_steps']} of "
                     f"{total['episodes_scored']} | {share.mean():.3f} [{share.max():.3f}] | "
                     f"{ratio.mean():.3f} [{ratio.min():.3f}, {ratio.max():.3f}] |")
    evaluated = {(r["run"], r["iteration"]): r for r in rows if "test_episodes" in r}
    if evaluated:
        test = {c: sum(r[c] for r in evaluated.values()) for c in COLUMNS[-4:]}
        lines.append("")
        lines.append(f"When the same policies drove ({len(evaluated)} evaluations): {test['test_episodes']} test "
                     f"episodes, {test['test_episodes_with_wrong_switch']} with a wrong switch; "
                     f"{test['test_failures']} failed, {test['test_failures_with_wrong_switch']} of them after a "
                     f"wrong switch.")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("experiments", nargs="+", type=Path, help="dipa run experiment folders")
    parser.add_argument("--csv", type=Path, help="write the per-run rows here")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--rollouts-csv", type=Path, help="write the per-evaluation rollout rows here")
    parser.add_argument("--rollouts-only", action="store_true", help="only the rollout rows, no Σ estimates")
    parser.add_argument("--held-out-iterations", default="all",
                        help="comma-separated iterations to cross-fit, 'all' or 'none' [default: all]")
    args = parser.parse_args()
    chosen = {"all": None, "none": set()}.get(args.held_out_iterations)
    if chosen is None and args.held_out_iterations != "all":
        chosen = {int(k) for k in args.held_out_iterations.split(",")}
    roots = [root for experiment in args.experiments
             for root in sorted(p for p in experiment.iterdir() if (p / "meta" / "dipa.json").exists())]
    if args.rollouts_csv or args.rollouts_only:
        driven = [r for root in roots for r in rollout_rows(root)]
        if args.rollouts_csv:
            write_csv(args.rollouts_csv, ROLLOUT_COLUMNS, driven)
        print(rollout_summary(driven))
        if args.rollouts_only:
            return
    rows = [r for root in roots for r in run_rows(root, chosen, args.folds)]
    if args.csv:
        write_csv(args.csv, COLUMNS, rows)
    print(summary(rows))


def write_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(rows)


if __name__ == "__main__":
    main()
