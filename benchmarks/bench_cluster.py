"""A small pick-and-place study on a local Ray cluster of one node, then of two, and the ratio.

    python benchmarks/bench_cluster.py                     # dipa,bc × 2 seeds, 2 iterations of 2 episodes
    python benchmarks/bench_cluster.py --pace fast --iterations 3

Nodes of 1 CPU each, started on this machine with ``ray.cluster_utils.Cluster`` (real raylets
and object stores), so the two-node study has twice the CPUs: the ratio is what a second
machine would give when this one has at least two free cores. Each study writes a fresh
experiment folder; before each, every node's worker process has imported dipa, torch and
MuJoCo once (a start-up a long study pays once per node, not per step). Also prints what
travelled per step: the bytes of the files sent to the node and sent back, by kind of step.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from dipa_cli.loop.run import RunConfig, run_experiment

NODE = {"num_cpus": 1, "object_store_memory": 200 << 20}


def study(out: Path, args) -> dict:
    config = RunConfig(task="pick_place", methods=args.methods.split(","), out=out, iterations=args.iterations,
                       episodes=args.episodes, seeds=args.seeds, test_episodes=args.test_episodes,
                       task_grid={"n_objects": [1], "pace": [args.pace]},
                       train={"epochs": args.epochs, "patience": 20}, cluster="ray")
    started = time.perf_counter()
    summary = run_experiment(config)
    summary["measured_wall"] = time.perf_counter() - started
    return summary


def warm_up(ray) -> None:
    """One task on every node, in the step tasks' environment, so their worker processes exist
    and have imported what a step imports."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from dipa_cli.loop.cluster import STEP_CPUS, STEP_ENV

    @ray.remote(num_cpus=STEP_CPUS)
    def imports() -> None:
        import dipa_cli.learning.train  # noqa: F401  (torch)
        import dipa_cli.rollout.collect  # noqa: F401  (MuJoCo through the tasks)
        import dipa_cli.tasks.pick_place  # noqa: F401

    ray.get([imports.options(runtime_env={"env_vars": STEP_ENV},
                             scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)).remote()
             for node in ray.nodes() if node["Alive"]])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="dipa,bc")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--test-episodes", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--pace", default="paper", choices=["paper", "fast"])
    args = parser.parse_args()

    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={**NODE, "include_dashboard": False})
    ray.init(address=cluster.address, log_to_driver=False, logging_level="warning")  # one job for both studies
    try:
        with tempfile.TemporaryDirectory() as tmp:
            warm_up(ray)
            one = study(Path(tmp) / "one-node", args)
            cluster.add_node(**NODE)
            cluster.wait_for_nodes()
            warm_up(ray)
            two = study(Path(tmp) / "two-nodes", args)
    finally:
        ray.shutdown()
        cluster.shutdown()
    print(f"pick_place, {args.methods} × {args.seeds} seeds, {args.iterations} iterations of {args.episodes} "
          f"episodes, {args.test_episodes} test episodes, pace {args.pace}, {args.epochs} epochs")
    for name, summary in (("1 node ", one), ("2 nodes", two)):
        print(f"{name}: {summary['measured_wall']:7.1f} s wall, {sum(summary['step_seconds'].values()):7.1f} s "
              f"in the steps on the nodes (steps per node: {summary['nodes']})")
    print(f"ratio (1 node / 2 nodes): {one['measured_wall'] / two['measured_wall']:.2f}")
    print("bytes per step (mean over the two-node study):")
    for step, count in two["steps_run"].items():
        if count:
            print(f"  {step:<12} sent {two['bytes_sent'][step] / count:>10,.0f}   "
                  f"returned {two['bytes_returned'][step] / count:>10,.0f}   ({count} steps)")


if __name__ == "__main__":
    main()
