"""``evaluate``: run the learned system alone on the task from held-out seeds.

The mode policy picks the mode, the action policy acts in manual modes and the task's
automatic policy in automatic ones: no operator, no disturbance. The task's judge (``Task.judge``,
an operator such as the scripted one), where the task names one, only watches: in every visited
state it says which mode it would choose, so each episode's first wrong switch (from, to, step)
is recorded.

An episode also ends, as a failure, once the system has stalled: ``stall_steps`` control steps
in a row in which no state component moved by more than ``rollout.episode.STALL_TOLERANCE`` and the mode did not
change. The learned system and the simulation are deterministic, so a system that has come to
rest this way stays there: re-evaluating the pick-and-place study's final iterations without
the rule changed no outcome (``benchmarks/stall_check.py``), and about a quarter of all test
steps had been spent standing still until the step limit.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dipa_cli.artifacts import METRICS_FILE, ROLLOUTS_FILE, EvaluationMetrics, evaluations_dir
from dipa_cli.dataset.paths import check_can_write, check_name, check_no_links
from dipa_cli.dataset.storage import dumps_json, write_bytes_atomic
from dipa_cli.errors import DipaError
from dipa_cli.learning.policy import Policy
from dipa_cli.rollout.episode import Driver, EpisodeRun, run_episodes
from dipa_cli.rollout.seeding import episode_seed

STALL_STEPS = 10
"""Steps standing still that end a test episode, unless configured otherwise."""


@dataclass
class EvaluateConfig:
    dataset: Path
    """Dataset whose iteration-k policies are evaluated."""
    iteration: int
    """Iteration k of the trained policies (``dipa train --iter k``)."""
    episodes: int = 10
    """Test episodes per training seed."""
    task_options: dict[str, Any] = field(default_factory=dict)
    """Overrides of the dataset's task configuration (e.g. another threshold or N)."""
    constrained: bool = True
    """Mode decoding bound to the task's cycle (stay or advance); False: free arg-max."""
    seed: int = 0
    """Root seed of the held-out test episodes (distinct from every collection seed)."""
    workers: int | None = None
    """Worker processes; default: the CPU count."""
    name: str | None = None
    """Name of the stored evaluation (a plain folder name) [default: derived from the options]."""
    stall_steps: int = STALL_STEPS
    """End an episode as failed after this many control steps standing still; 0 never does."""
    lerobot_policy: Path | None = None
    """Evaluate this policy trained by lerobot-train (its ``pretrained_model`` folder) instead of
    iteration k's checkpoint set, on the task without partial automation (``iteration`` unused)."""

    def __post_init__(self):
        if self.episodes < 1:
            raise DipaError(f"--episodes must be ≥ 1, got {self.episodes}")
        if self.stall_steps < 0:
            raise DipaError(f"--stall-steps must be ≥ 0, got {self.stall_steps}")
        if self.name is not None:
            check_name(self.name, "--name")

    @property
    def label(self) -> str:
        return self.name or "_".join([f"iter-{self.iteration:03d}", *self._option_parts()])

    def lerobot_label(self, policy_type: str) -> str:
        """The folder name of the evaluation of a LeRobot policy of ``policy_type``."""
        return self.name or "_".join([f"lerobot-{policy_type}", *self._option_parts()])

    def _option_parts(self) -> list[str]:
        parts = [f"{k}-{v}" for k, v in sorted(self.task_options.items())]
        if not self.constrained:
            parts.append("free")
        if self.stall_steps != STALL_STEPS:  # another rule is another evaluation: never overwrite
            parts.append(f"stall-{self.stall_steps}")
        return parts


@dataclass
class EpisodeResult:
    training_seed: int
    episode: int
    env_seed: int
    success: bool
    steps: int
    mode_switches: int
    steps_per_mode: list[int]
    first_wrong_switch: dict | None
    """{from, to, step} of the first switch the task's judge would not have made."""
    disagreement_steps: int | None
    """Steps whose learned mode differs from the operator's choice in the same state."""
    stalled: bool
    """Ended before the step limit because the system stood still (see ``stall_steps``)."""


LOCKSTEP_EPISODES = 16
"""Test episodes stepped together, their states going through the learned system as one batch."""


class PolicyDriver(Driver):
    """A learned system alone (``Policy``): its modes and manual actions for all running test
    episodes in one batch when it answers each row as alone (``lockstep``), row by row
    otherwise; the task's automation in automatic modes; no disturbance."""

    def __init__(self, task, system: Policy, *, constrained: bool):
        self.task, self.system, self.constrained = task, system, constrained
        self.manual = tuple(m.manual for m in task.modes)
        self.multimodal = len(task.modes) > 1
        if system.lockstep and LOCKSTEP_EPISODES > 1:
            self.decide, self.actions = system.decide_modes_each, system.manual_actions_each
            self.width = LOCKSTEP_EPISODES
        else:
            self.decide, self.actions, self.width = self._decide_each, self._act_each, 1

    def _decide_each(self, states, modes, constrained):
        return [self.system.decide_mode(s, int(m), constrained) for s, m in zip(states, modes)]

    def _act_each(self, states, modes):
        return [self.system.manual_action(s, int(m)) for s, m in zip(states, modes)]

    def begin(self, run: EpisodeRun) -> None:
        self.system.reset(run.seed)

    def modes(self, runs) -> list[int]:
        if not self.multimodal:
            return [run.mode for run in runs]
        states = np.stack([run.state for run in runs])
        return np.asarray(self.decide(states, np.array([run.mode for run in runs]), self.constrained)).tolist()

    def act(self, runs) -> None:
        by_hand = [run for run in runs if self.manual[run.mode]]
        if by_hand:
            actions = self.actions(np.stack([run.state for run in by_hand]), np.array([run.mode for run in by_hand]))
            for run, action in zip(by_hand, actions):
                run.act(action, disturbed=False)
        for run in runs:
            if not self.manual[run.mode]:
                run.act(self.task.auto_action(run.mode, run.state), disturbed=False)


def judged(run: EpisodeRun, judge, rng) -> tuple[np.ndarray, dict | None]:
    """The judge's mode in each recorded state of a finished test episode, from the mode the
    system was in as the step began, and the system's first switch the judge would not have
    made: {from, to, step}. The judge's ``next_mode`` depends on (state, mode) alone, so asking
    it once the episode is over gives what asking it at each step would."""
    t, modes = run.t, run.modes[:run.t].tolist()
    judgements, first_wrong = np.empty(t, np.int64), None
    judge.reset(run.first_state, rng=rng)
    for step, (before, mode) in enumerate(zip([run.first_mode, *modes], modes)):
        judgements[step] = choice = judge.next_mode(run.states[step], before)
        if first_wrong is None and mode != before and choice != mode:
            first_wrong = {"from": before, "to": mode, "step": step}
    return judgements, first_wrong


def outcome(run: EpisodeRun, judge, rng, n_modes: int) -> tuple[dict, dict]:
    """A finished test episode's result (``EpisodeResult``'s fields but the seeds) and rollout."""
    t, m = run.t, run.modes[:run.t]
    judgements, first_wrong = judged(run, judge, rng) if judge is not None else (np.full(t, -1, np.int64), None)
    result = {"success": run.success, "steps": t, "mode_switches": int(np.count_nonzero(np.diff(m))),
              "steps_per_mode": np.bincount(m, minlength=n_modes).tolist(),
              "first_wrong_switch": first_wrong,
              "disagreement_steps": int(np.count_nonzero(judgements != m)) if judge is not None else None,
              "stalled": run.stalled}
    return result, {"state": run.states[:t], "action": run.actions[:t], "mode": m, "operator_mode": judgements}


def _run_episodes(task, envs, system, judge, starts, *, constrained: bool,
                  stall_steps: int) -> list[tuple[dict, dict]]:
    """The test episodes ``starts`` ((env_seed, rng) each) on ``envs`` stepped together
    (``run_episodes``); the one ``judge`` (or None) watches each finished episode in turn,
    reset with its own ``rng``."""
    runs = run_episodes(task, envs, PolicyDriver(task, system, constrained=constrained),
                        [env_seed for env_seed, _ in starts], stall_steps=stall_steps)
    return [outcome(run, judge, rng, len(task.modes)) for run, (_, rng) in zip(runs, starts)]


def _run_episode(task, env, system, judge, *, env_seed: int, rng, constrained: bool,
                 stall_steps: int) -> tuple[dict, dict]:
    """One test episode on its own."""
    return _run_episodes(task, [env], system, judge, [(env_seed, rng)], constrained=constrained,
                         stall_steps=stall_steps)[0]


def _evaluate_system(job: dict) -> tuple[list[dict], list[dict]]:
    """One training seed's test episodes (runs in a worker process)."""
    from dipa_cli.tasks.base import TaskConfigError

    try:
        return _evaluate_episodes(job)
    except TaskConfigError as err:  # a robot that does not match its task file
        raise DipaError(str(err)) from None


def _evaluate_episodes(job: dict) -> tuple[list[dict], list[dict]]:
    from dipa_cli.operators.registry import load_operator
    from dipa_cli.tasks.registry import load_task

    system = job["system"]
    task = load_task(job["task"], **job["task_config"])
    width = PolicyDriver(task, system, constrained=job["constrained"]).width
    width = 1 if task.single_env else min(width, len(job["episodes"]))
    envs = []
    try:
        for _ in range(width):
            envs.append(task.make_env())
        judge = load_operator(task.judge, task) if task.judge else None
        system.watch(envs[0])
        starts = [episode_seed(job["seed"], "evaluate", e) for e in job["episodes"]]
        outcomes = _run_episodes(task, envs, system, judge, starts, constrained=job["constrained"],
                                 stall_steps=job["stall_steps"])
    finally:  # however it ends (a robot's env disconnects it)
        for env in envs:
            env.close()
    results = [asdict(EpisodeResult(training_seed=system.seed, episode=e, env_seed=env_seed, **result))
               for e, (env_seed, _), (result, _) in zip(job["episodes"], starts, outcomes)]
    return results, [rollout for _, rollout in outcomes]


def summarize(results: list[dict]) -> dict:
    by_seed: dict[int, list[dict]] = {}
    for r in results:
        by_seed.setdefault(r["training_seed"], []).append(r)
    rates = [np.mean([r["success"] for r in rs]) for rs in by_seed.values()]
    ok = [r for r in results if r["success"]]
    wrong = [r for r in results if r["first_wrong_switch"]]

    def switch_counts(rows):
        pairs = [(r["first_wrong_switch"]["from"], r["first_wrong_switch"]["to"]) for r in rows]
        return {f"{a}->{b}": pairs.count((a, b)) for a, b in sorted(set(pairs))}

    return {
        "success_rate": float(np.mean(rates)),
        "success_rate_std": float(np.std(rates)),
        "success_rate_per_seed": {str(s): float(v) for s, v in zip(by_seed, rates)},
        "episodes": len(results),
        "steps_to_success": float(np.mean([r["steps"] for r in ok])) if ok else None,
        "mode_switches": float(np.mean([r["mode_switches"] for r in results])),
        "steps_per_mode": np.mean([r["steps_per_mode"] for r in results], axis=0).tolist(),
        "episodes_with_wrong_switch": len(wrong),
        "first_wrong_switches": switch_counts(wrong),
        "failed_episodes": len(results) - len(ok),
        "failed_with_wrong_switch": sum(1 for r in wrong if not r["success"]),
        "first_wrong_switches_in_failures": switch_counts([r for r in wrong if not r["success"]]),
        "stalled_episodes": sum(1 for r in results if r.get("stalled")),
    }


def evaluate(config: EvaluateConfig, progress: Callable[[dict], None] | None = None) -> EvaluationMetrics:
    """Evaluate every training seed's system of iteration k's checkpoint set (loaded once, so a
    training finishing meanwhile changes nothing); store metrics, with the set used, and
    rollouts; return the metrics."""
    from dipa_cli.dataset import DipaDataset
    from dipa_cli.dataset.metadata import missing_task_advice
    from dipa_cli.learning.checkpoints import load_set
    from dipa_cli.tasks.base import TaskConfigError
    from dipa_cli.tasks.registry import load_task

    root = Path(config.dataset)
    ds = DipaDataset.open(root)
    advice = missing_task_advice(ds)
    if advice:
        raise DipaError(advice)
    task_config = {**ds.task_config, **config.task_options}
    if config.lerobot_policy is not None:
        task_config = _without_partial_automation(task_config)
    try:
        task = load_task(ds.task_name, **task_config)
    except TaskConfigError as err:
        raise DipaError(str(err)) from None
    if config.lerobot_policy is not None:
        from dipa_cli.learning.lerobot_policy import LeRobotSet

        policy_set = LeRobotSet.load(config.lerobot_policy, task, ds)
        label, iteration, method = config.lerobot_label(policy_set.policy_type), policy_set.iteration, policy_set.method
        workers = 1  # one policy, held in this process (torch runs its own threads)
    else:
        policy_set = load_set(root, config.iteration, task)
        label, iteration, method = config.label, config.iteration, ds.method
        workers = 1 if task.single_env else config.workers or os.cpu_count() or 1
    out = evaluations_dir(root) / check_name(label, "evaluation name")
    check_no_links(root, out.relative_to(root), "evaluation")
    check_can_write(root, out)  # before the episodes run, not after
    # Several workers: each seed's episodes split in as many jobs, so every core is busy even
    # with one seed. One: one job per seed. A job steps its episodes together (_run_episodes).
    per_job = -(-config.episodes // workers)
    jobs = [{"system": system, "task": ds.task_name, "task_config": task_config,
             "episodes": list(range(lo, min(lo + per_job, config.episodes))),
             "seed": config.seed, "constrained": config.constrained, "stall_steps": config.stall_steps}
            for system in policy_set.systems for lo in range(0, config.episodes, per_job)]
    started = time.perf_counter()
    results, rollouts = [], []
    with _pool(min(workers, len(jobs))) as pool:
        for res, rolls in pool.map(_evaluate_system, jobs):
            results += res
            rollouts += rolls
            if progress:
                for r in res:
                    progress(r)
    metrics: EvaluationMetrics = {"dataset": str(config.dataset), "iteration": iteration, "method": method,
               "task": ds.task_name, "task_config": task_config, "constrained_decoding": config.constrained,
               "test_seed": config.seed, "stall_steps": config.stall_steps, "judge": task.judge,
               "training_seeds": sorted({r["training_seed"] for r in results}), **policy_set.provenance(root),
               "seconds": time.perf_counter() - started, **summarize(results), "per_episode": results}
    _store(out, metrics, results, rollouts)
    metrics["stored_in"] = str(out)
    return metrics


def _without_partial_automation(task_config: dict) -> dict:
    """A LeRobot policy gives every action itself: it is evaluated on the task without partial
    automation, as BC and DART are."""
    if task_config.get("partial_automation") is True:
        return {**task_config, "partial_automation": False}
    return task_config


class _InProcess:
    """The ``map`` of a pool, run in this process (one worker: no start-up cost)."""

    def map(self, fn, jobs):
        return map(fn, jobs)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


def _pool(workers: int):
    if workers <= 1:
        return _InProcess()
    import multiprocessing

    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"))


def _store(out: Path, metrics: EvaluationMetrics, results: list[dict], rollouts: list[dict]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dipa_cli.dataset.storage import tmp_name

    out.mkdir(parents=True, exist_ok=True)
    cols: dict[str, list] = {k: [] for k in ("training_seed", "episode", "step", "state", "action", "mode",
                                            "operator_mode")}
    for r, roll in zip(results, rollouts):
        t = len(roll["mode"])
        cols["training_seed"].append(np.full(t, r["training_seed"]))
        cols["episode"].append(np.full(t, r["episode"]))
        cols["step"].append(np.arange(t))
        for k in ("state", "action", "mode", "operator_mode"):
            cols[k].append(roll[k])
    table = pa.table({
        k: (pa.FixedSizeListArray.from_arrays(pa.array(np.concatenate(v).reshape(-1).astype(np.float32)),
                                              v[0].shape[1]) if k in ("state", "action")
            else pa.array(np.concatenate(v).astype(np.int64)))
        for k, v in cols.items()})
    tmp = tmp_name(out / ROLLOUTS_FILE)
    pq.write_table(table, tmp)
    os.replace(tmp, out / ROLLOUTS_FILE)
    write_bytes_atomic(out / METRICS_FILE, dumps_json(metrics))
