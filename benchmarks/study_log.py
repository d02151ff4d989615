"""A study's grids run with progress on the terminal and in ``study.log`` in its folder (appended
to, so a resumed study keeps one log), then its report; shared by the study scripts."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

from dipa_cli.loop.run import RunConfig, run_experiment
from dipa_cli.report.document import write_report


def run_logged(configs: Sequence[RunConfig], out: Path, preregistered: Path | None = None) -> None:
    log_path = Path(out) / "study.log"

    def log(line: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}"
        print(line, flush=True)
        with log_path.open("a") as log_file:
            log_file.write(line + "\n")

    started = time.perf_counter()
    summary = run_experiment(configs, preregistered=preregistered,
                             progress=lambda msg, done, total: log(f"[{done}/{total}] {msg}"))
    wall = time.perf_counter() - started
    paths = write_report(out)
    log(json.dumps({"wall_seconds": round(wall), "runs": summary["runs"],
                    **({"protocol_differences": summary.get("protocol_differences")} if preregistered else {}),
                    "worker_seconds_by_step": {k: round(v) for k, v in summary["step_seconds"].items()},
                    "report": str(paths["markdown"])}))
