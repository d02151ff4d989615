"""What a report was made from: the study's recorded settings, dipa's version, the git commit."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from dipa_cli.errors import DipaError
from dipa_cli.report.tables import count

SETTINGS_HEADER = ["invocation", "setting", "value"]


def settings_rows(experiment: dict | None, path: Path) -> list[list[str]]:
    """One row per recorded setting of each ``dipa run`` invocation in ``experiment.json``
    (the list of run names as its length)."""
    if experiment is None:
        return []
    invocations = experiment.get("invocations") if isinstance(experiment, dict) else None
    if not (isinstance(invocations, list) and all(isinstance(i, dict) for i in invocations)):
        raise DipaError(f"{path / 'experiment.json'} is not an experiment record (no list of invocations); "
                        f"move it aside")
    rows = []
    for number, invocation in enumerate(invocations, 1):
        for key, value in invocation.items():
            if key == "runs" and isinstance(value, list):
                text = count(len(value), "run")
            else:
                text = value if isinstance(value, str) else json.dumps(value, sort_keys=True, ensure_ascii=False)
            rows.append([str(number), str(key), text])
    return rows


def dipa_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dipa")
    except PackageNotFoundError:
        return "unknown"


def git_commit(directory: Path | None = None) -> str:
    """``git rev-parse HEAD`` of ``directory`` (the working directory by default); "unknown"
    without git or outside a repository."""
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=directory, capture_output=True, text=True,
                              timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = done.stdout.strip()
    return commit if done.returncode == 0 and commit else "unknown"
