"""What a report was made from: the study's recorded settings, dipa's version, the git commit."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from dipa_cli.errors import DipaError
from dipa_cli.report.claims import claims_from_record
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


def code_version() -> dict:
    """The code a study runs: ``git describe --always --dirty`` and the commit of dipa's own
    checkout (None when the package is not in one, e.g. installed from a wheel), and dipa's version."""
    import dipa_cli

    checkout = Path(dipa_cli.__file__).resolve().parent.parent
    describe = commit = None
    if _git(checkout, "rev-parse", "--show-toplevel") == str(checkout):
        describe = _git(checkout, "describe", "--always", "--dirty", "--tags")
        commit = _git(checkout, "rev-parse", "HEAD")
    return {"describe": describe, "commit": commit, "version": dipa_version()}


def _git(directory: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(directory), *args], capture_output=True, text=True, timeout=10,
                              check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return (done.stdout.strip() or None) if done.returncode == 0 else None


def preregistered_comparisons(protocol: dict | None, path: Path) -> tuple[str, tuple] | None:
    """The comparisons of the first pre-registered protocol a start of the study was given that
    lists any (``report.claims.claims_from_record``), as ``(file, claims)``; None when none
    does, and the report then decides the task's own claims."""
    starts = protocol.get("starts") if isinstance(protocol, dict) else None
    planned = next((s["preregistered"] for s in starts or () if isinstance(s, dict)
                    and isinstance(s.get("preregistered"), dict) and s["preregistered"].get("comparisons") is not None),
                   None) if isinstance(starts, list) else None
    if planned is None:
        return None
    try:
        return str(planned.get("file")), claims_from_record(planned["comparisons"])
    except ValueError as err:
        raise DipaError(f"{path / 'protocol.json'}: its pre-registered {err}; move it aside") from None


def protocol_lines(protocol: dict | None, experiment: dict | None, path: Path) -> list[str]:
    """One line per start of the study recorded in ``protocol.json``: when, the command, the
    code, and the differences from the pre-registered protocol when one was given; for a study
    folder without the record, a line that says so."""
    if protocol is None:
        return [] if experiment is None else ["No protocol record (protocol.json): the study was started before "
                                              "dipa wrote one, so its code commit at the start is not known."]
    starts = protocol.get("starts") if isinstance(protocol, dict) else None
    if not (isinstance(starts, list) and all(isinstance(s, dict) and isinstance(s.get("code"), dict)
                                             for s in starts)):
        raise DipaError(f"{path / 'protocol.json'} is not a protocol record (no list of starts); move it aside")
    lines = []
    for start in starts:
        code = start["code"]
        line = (f"Started {start.get('started', '?')}: `{start.get('command', '?')}` with the code at "
                f"{code.get('describe') or 'no git checkout'} (dipa {code.get('version', '?')}).")
        planned = start.get("preregistered")
        if isinstance(planned, dict):
            differences = planned.get("differences") or []
            line += (f" Pre-registered protocol {planned.get('file')}: "
                     + (f"{len(differences)} difference(s): " + "; ".join(map(str, differences)) + "."
                        if differences else "no difference."))
        else:
            line += " No pre-registered protocol was given to compare with."
        lines.append(line)
    return lines
