"""Where the commands store what they compute: beside a dataset's episodes, and in an experiment.

```
<dataset>/dipa/                            (``dataset.layout.ARTIFACTS_DIR``; LeRobot ignores it)
├── policies/iter-<k>/                     checkpoint sets (``learning.checkpoints``), in the manifest
├── evaluations/<name>/rollouts.parquet    an evaluation's test steps (``rollout.evaluate``)
├── evaluations/<name>/metrics.json        its metrics (``EvaluationMetrics``), written last: it marks
│                                          the evaluation done
└── timing.json                            a run's wall time per step of Alg. 1 (``dipa run``)
<experiment>/                              (``dipa run --out``)
├── experiment.json                        every invocation's configuration and runs
├── timing.json                            every invocation's wall and step times
└── <run name>/                            one run's dataset (``loop.plan.RunSpec.name``)
```

Files are written whole or not at all (``dataset.storage.write_bytes_atomic``, ``tmp_name``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypedDict

from dipa_cli.dataset.layout import ARTIFACTS_DIR
from dipa_cli.errors import DipaError

POLICIES_DIR = ARTIFACTS_DIR / "policies"
EVALUATIONS_DIR = ARTIFACTS_DIR / "evaluations"
METRICS_FILE = "metrics.json"
ROLLOUTS_FILE = "rollouts.parquet"
RUN_TIMING = ARTIFACTS_DIR / "timing.json"
EXPERIMENT_FILE = "experiment.json"
EXPERIMENT_TIMING = "timing.json"
PROTOCOL_FILE = "protocol.json"


def evaluations_dir(dataset: Path) -> Path:
    return Path(dataset) / EVALUATIONS_DIR


def metrics_path(dataset: Path, evaluation: str) -> Path:
    return evaluations_dir(dataset) / evaluation / METRICS_FILE


def rollouts_path(dataset: Path, evaluation: str) -> Path:
    return evaluations_dir(dataset) / evaluation / ROLLOUTS_FILE


def run_timing_path(dataset: Path) -> Path:
    return Path(dataset) / RUN_TIMING


class EvaluationMetrics(TypedDict, total=False):
    """An evaluation's ``metrics.json``, as ``rollout.evaluate`` writes it and ``report`` reads it
    (besides these, the checkpoint set's provenance: ``policy_set`` and ``policies``, or a LeRobot
    policy's ``lerobot_policy`` and ``modes``)."""

    dataset: str
    iteration: int
    method: str | None
    task: str
    task_config: dict[str, Any]
    constrained_decoding: bool
    test_seed: int
    stall_steps: int
    judge: str | None
    training_seeds: list[int]
    seconds: float
    success_rate: float
    success_rate_std: float
    success_rate_per_seed: dict[str, float]
    episodes: int
    steps_to_success: float | None
    mode_switches: float
    steps_per_mode: list[float]
    episodes_with_wrong_switch: int
    first_wrong_switches: dict[str, int]
    failed_episodes: int
    failed_with_wrong_switch: int
    first_wrong_switches_in_failures: dict[str, int]
    stalled_episodes: int
    per_episode: list[dict[str, Any]]
    """One ``rollout.evaluate.EpisodeResult`` per test episode."""
    stored_in: str
    """Where it was stored (in what ``evaluate`` returns, not in the file)."""


_READ_FIELDS = {"iteration": int, "success_rate": (int, float), "episodes": int, "per_episode": list}
"""The fields of ``EvaluationMetrics`` that every reader relies on."""


def checked_metrics(metrics: Any, path: Path) -> EvaluationMetrics:
    """``metrics`` read from ``path`` (untrusted), refused unless it has the fields readers rely on."""
    problems = [] if isinstance(metrics, dict) else ["not a table"]
    if not problems:
        problems = [f"{key} is missing or not {getattr(kind, '__name__', 'a number')}"
                    for key, kind in _READ_FIELDS.items()
                    if not isinstance(metrics.get(key), kind) or isinstance(metrics.get(key), bool)]
    if not problems and not all(isinstance(e, dict) and isinstance(e.get("success"), bool)
                                for e in metrics["per_episode"]):
        problems = ["per_episode entries lack a success flag"]
    if problems:
        raise DipaError(f"{path} is not an evaluation's metrics ({problems[0]}); move it aside or run "
                        f"`dipa evaluate` again")
    return metrics
