"""Why DART trails BC on pick-and-place: measurements on no-PA runs, and diagnostic DART variants.

    python benchmarks/dart_diagnosis.py analyse /tmp/dart-study /tmp/dart-fixed-0.1
    python benchmarks/dart_diagnosis.py variant --out /tmp/dart-fixed-0.1 --sigma fixed:0.1
    python benchmarks/dart_diagnosis.py variant --out /tmp/dart-seg13 --disturb-segments 1,3

``analyse`` reads the no-PA runs (DART, BC) of experiment folders made by ``dipa run`` or by
``variant``, and prints one row per (folder, method), averaged over the runs:

- Σ_K per action dimension (K the last iteration);
- reach steps per box in the data of iterations 2..K;
- around the reach → grasp switch, in the data of iterations 2..K: of the steps with the gripper
  open (θ ≥ 0.9), within 1.5 cm of the box to move in X and Y and with the fingertips below
  3.5 cm, the share the operator labelled with the grasp (segment 2) rather than the reach
  (segment 1);
- the final policies' Δθ at the switch: their mean output at the first grasp step of the run's
  own iteration-1 episodes (collected with Σ_1 = 0 by every method; the label there is −1);
- test success in the final iteration and over iterations 2..K, the final iteration's stalled
  episodes, and where they stood (gripper X minus the box's X: median [10 %, 90 %], fingertip
  height, θ).

The runs are of the no-PA operator style ``pa_segments`` (``dipa run … --option
operator_style=pa_segments``; ``variant`` uses it), the one this diagnosis is about: the scripted
operator walks the segments of the PA variant itself, and the segment of each recorded step is
found again by the same walk (``PickPlaceController.finished``).

``variant`` runs Alg. 1 for DART with one change, through the same steps and seeds as
``dipa run`` (collection seeds, one training seed = the run's seed, test seeds):
``--sigma fixed:V`` replaces every estimate by V on each dimension, ``--sigma cap:V`` caps each
dimension of the estimate at V, ``--disturb-segments`` disturbs only the operator's steps in
those segments (the ε stream is drawn on every step either way). These are diagnostics, not
methods: the Σ they collect with is not DART's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dipa_cli.artifacts import evaluations_dir
from dipa_cli.dataset import DipaDataset
from dipa_cli.errors import DipaError
from dipa_cli.learning.checkpoints import load_set
from dipa_cli.learning.disturbance import update_disturbance
from dipa_cli.loop.steps import TrainIterationConfig, train_iteration
from dipa_cli.methods import get_method
from dipa_cli.operators.registry import load_operator
from dipa_cli.operators.scripted import PickPlaceController
from dipa_cli.rollout.collect import open_for_collection, resolve_task, sigma_for_iteration
from dipa_cli.rollout.episode import Disturbance, run_operator_episode
from dipa_cli.rollout.evaluate import EvaluateConfig, evaluate
from dipa_cli.rollout.seeding import episode_seed
from dipa_cli.tasks import pick_place
from dipa_cli.tasks.registry import load_task

REACH, GRASP = 1, 2
NEAR_XY, NEAR_Z, OPEN = 1.5, 3.5, 0.9


# Segments of no-PA episodes --------------------------------------------------------------

class SegmentWalk:
    """The no-PA scripted operator's walk through the PA variant's segments, from states alone."""

    def __init__(self, task):
        self.pa_task = type(task)(**{**task.config, "partial_automation": True})
        self.controller = PickPlaceController(self.pa_task)
        self.segment = self.pa_task.cycle[0]

    def reset(self) -> None:
        self.segment = self.pa_task.cycle[0]

    def step(self, state: np.ndarray) -> int:
        if self.controller.finished(self.segment, state):
            self.segment = self.pa_task.next_mode(self.segment)
        return self.segment

    def of_episode(self, states: np.ndarray) -> np.ndarray:
        self.reset()
        return np.array([self.step(s) for s in states])


def box_to_move(task, states: np.ndarray) -> np.ndarray:
    """(T, 3) centre of the lowest-numbered box not resting in the blue area (the last box once
    all rest)."""
    objects = task.objects(states)
    unplaced = ~pick_place.resting_in_blue_area(objects)
    index = np.where(unplaced.any(axis=1), unplaced.argmax(axis=1), task.n_objects - 1)
    return objects[np.arange(len(states)), index]


# analyse ---------------------------------------------------------------------------------

def analyse_run(run: Path) -> dict:
    ds = DipaDataset.open(run)
    task = load_task(ds.task_name, **ds.task_config)
    walk = SegmentWalk(task)
    last = max(ds.iterations)
    near = {REACH: 0, GRASP: 0}
    later = ds.episodes(range(2, last + 1))
    reach_steps = 0
    for ep in later:
        segment = walk.of_episode(ep.state)
        reach_steps += int(np.count_nonzero(segment == REACH))
        gripper, box = task.gripper(ep.state), box_to_move(task, ep.state)
        close = ((gripper[:, 3] >= OPEN) & np.all(np.abs(gripper[:, :2] - box[:, :2]) < NEAR_XY, axis=1)
                 & (gripper[:, 2] < NEAR_Z))
        for s in near:
            near[s] += int(np.count_nonzero(close & (segment == s)))
    switch_states = []
    for ep in ds.episodes([1]):
        segment = walk.of_episode(ep.state)
        switch_states.append(ep.state[np.flatnonzero((segment[1:] == GRASP) & (segment[:-1] == REACH)) + 1])
    switch_states = np.concatenate(switch_states)
    system = load_set(run, last).systems[0]
    delta_theta = system.manual_actions(switch_states, np.zeros(len(switch_states), np.int64))[:, 3]

    final, pooled, stalled_at = [], [], []
    for k in range(2, last + 1):
        evaluation = evaluations_dir(run) / f"iter-{k:03d}"
        metrics = json.loads((evaluation / "metrics.json").read_text())
        pooled += [r["success"] for r in metrics["per_episode"]]
        if k < last:
            continue
        final = [r["success"] for r in metrics["per_episode"]]
        rollouts = _final_states(evaluation)
        for r in metrics["per_episode"]:
            if r["stalled"]:
                state = rollouts[(r["training_seed"], r["episode"])]
                box = box_to_move(task, state[None])[0]
                stalled_at.append([state[0] - box[0], state[2], state[3]])
    return {"method": ds.method, "sigma": ds.sigma(last), "grasp_share": near[GRASP] / max(1, sum(near.values())),
            "delta_theta": float(delta_theta.mean()),
            "reach_steps": reach_steps / (len(later) * task.n_objects), "final": final, "pooled": pooled,
            "stalled_at": stalled_at, "iterations": last}


def _final_states(evaluation: Path) -> dict[tuple[int, int], np.ndarray]:
    import pyarrow.parquet as pq

    table = pq.read_table(evaluation / "rollouts.parquet").to_pydict()
    last: dict[tuple[int, int], np.ndarray] = {}
    for seed, episode, state in zip(table["training_seed"], table["episode"], table["state"]):
        last[(seed, episode)] = np.asarray(state, np.float32)  # rows are in step order
    return last


def analyse(folders: list[Path]) -> None:
    print("| folder | method | runs | Σ_K x / y / z / θ | reach steps per box | grasp share near the switch "
          "| Δθ at the switch "
          "| success, final | success, iter 2..K | stalled, final | where stalled: dx, z, θ |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for folder in folders:
        runs = sorted(p for p in folder.iterdir() if (p / "meta" / "info.json").exists()
                      and not get_method(DipaDataset.open(p).method).partial_automation)
        results = [analyse_run(run) for run in runs]
        for method in sorted({r["method"] for r in results}):
            rs = [r for r in results if r["method"] == method]
            sigma = np.mean([r["sigma"] for r in rs], axis=0)
            final = sum((r["final"] for r in rs), [])
            pooled = sum((r["pooled"] for r in rs), [])
            at = np.array(sum((r["stalled_at"] for r in rs), []))
            where = (f"{np.median(at[:, 0]):+.1f} [{np.percentile(at[:, 0], 10):+.1f}, "
                     f"{np.percentile(at[:, 0], 90):+.1f}], {np.median(at[:, 1]):.1f}, {np.median(at[:, 2]):.2f}"
                     if len(at) else "–")
            print(f"| {folder.name} | {method} | {len(rs)} | {' / '.join(f'{v:.2f}' for v in sigma)} "
                  f"| {np.mean([r['reach_steps'] for r in rs]):.1f} "
                  f"| {np.mean([r['grasp_share'] for r in rs]) * 100:.0f} % "
                  f"| {np.mean([r['delta_theta'] for r in rs]):+.2f} | {sum(final)}/{len(final)} "
                  f"| {sum(pooled)}/{len(pooled)} | {len(at)}/{len(final)} | {where} |")


# variant ---------------------------------------------------------------------------------

class _SegmentDisturbance:
    """Σ_k's ε on the steps whose operator segment is in ``segments``, zero on the others."""

    def __init__(self, inner: Disturbance, walk: SegmentWalk, segments: set[int]):
        self.inner, self.walk, self.segments = inner, walk, segments
        self.is_zero = inner.is_zero

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        eps = self.inner.sample(rng)
        return eps if self.walk.segment in self.segments else np.zeros_like(eps)


class _WalkingOperator:
    """The scripted operator, with the segment walk advanced on every ``act`` so that the
    disturbance knows the segment of the step it is drawn for."""

    def __init__(self, operator, walk: SegmentWalk):
        self.operator, self.walk = operator, walk

    def __getattr__(self, name):
        return getattr(self.operator, name)

    def reset(self, state, *, rng):
        self.walk.reset()
        self.operator.reset(state, rng=rng)

    def act(self, state, mode):
        self.walk.step(state)
        return self.operator.act(state, mode)


def _collect(root: Path, task, method, k: int, episodes: int, seed: int, segments: set[int]) -> None:
    """``dipa collect`` for iteration k (same seeds), disturbing only the steps in ``segments``."""
    with open_for_collection(root, task, method) as ds:
        sigma = sigma_for_iteration(ds, k, method)
        walk = SegmentWalk(task)
        operator = _WalkingOperator(load_operator("scripted", task), walk)
        disturbance = _SegmentDisturbance(Disturbance(sigma, len(task.action_names)), walk, segments)
        env = task.make_env()
        try:
            ds.append_episodes([run_operator_episode(task, env, operator, seed=env_seed, disturbance=disturbance,
                                                     rng=rng, iteration=k)
                                for env_seed, rng in (episode_seed(seed, "collect", k, j) for j in range(episodes))])
        finally:
            env.close()
        ds.compact()


def _next_sigma(rule: str, estimate: np.ndarray) -> np.ndarray:
    kind, _, value = rule.partition(":")
    if kind == "estimate":
        return estimate
    if kind == "fixed":
        return np.full_like(estimate, float(value))
    if kind == "cap":
        return np.minimum(estimate, float(value))
    raise ValueError(f"--sigma must be estimate, fixed:V or cap:V, got {rule!r}")


def variant_plan(args: argparse.Namespace) -> tuple[object, set[int], dict[int, Path]]:
    """The task, the disturbed segments and seed → run folder; DipaError or ValueError for a bad
    option or a run folder that exists already, before any work."""
    _next_sigma(args.sigma, np.zeros(1))
    task = resolve_task("pick_place", {"n_objects": args.objects, "operator_style": "pa_segments"}, get_method("dart"))
    segments = {int(s) for s in args.disturb_segments.split(",")}
    roots = {s: args.out / f"pick_place_dart_n_objects-{args.objects}_operator_style-pa_segments_seed-{s}"
             for s in range(args.first_seed, args.first_seed + args.runs)}
    for root in roots.values():
        if root.exists():
            raise ValueError(f"{root} exists; a variant starts from an empty folder")
    return task, segments, roots


def variant(args: argparse.Namespace, task, segments: set[int], roots: dict[int, Path]) -> None:
    method = get_method("dart")
    for seed, root in roots.items():
        for k in range(1, args.iterations + 1):
            _collect(root, task, method, k, args.episodes, seed, segments)
            train_iteration(TrainIterationConfig(dataset=root, iteration=k, seeds=1, first_seed=seed))
            with DipaDataset.open(root, write=True) as ds:
                systems = list(load_set(root, k).systems)
                estimate = update_disturbance(systems, ds.episodes([k]), task, method)
                ds.set_sigma(k + 1, _next_sigma(args.sigma, estimate.sigma), full_covariance=False,
                             provenance={"source": "manual", "method": method.name,
                                         "diagnostic_rule": args.sigma,
                                         "disturbed_segments": sorted(segments),
                                         "estimated_sigma": estimate.sigma.tolist()})
            evaluate(EvaluateConfig(dataset=root, iteration=k, episodes=args.test_episodes, seed=seed,
                                    workers=1, name=f"iter-{k:03d}"))
            print(f"{root.name} iteration {k} done", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    a = sub.add_parser("analyse", help="measure the no-PA runs of experiment folders")
    a.add_argument("folders", type=Path, nargs="+")
    v = sub.add_parser("variant", help="run a diagnostic DART variant")
    v.add_argument("--out", type=Path, required=True)
    v.add_argument("--sigma", default="estimate", help="estimate, fixed:V or cap:V (variance per dimension)")
    v.add_argument("--disturb-segments", default="0,1,2,3", help="operator segments that get ε")
    v.add_argument("--runs", type=int, default=3, help="runs, as in dipa run")
    v.add_argument("--first-seed", type=int, default=0, help="seed of the first run; the runs' seeds are consecutive")
    v.add_argument("--objects", type=int, default=1, help="number of objects N")
    v.add_argument("--iterations", type=int, default=5, help="DIPA iterations K")
    v.add_argument("--episodes", type=int, default=10, help="episodes collected per iteration")
    v.add_argument("--test-episodes", type=int, default=10, help="evaluation episodes per iteration")
    args = parser.parse_args()
    if args.command == "analyse":
        analyse(args.folders)
        return
    try:
        plan = variant_plan(args)
    except (DipaError, ValueError) as err:
        parser.error(str(err))
    variant(args, *plan)


if __name__ == "__main__":
    main()
