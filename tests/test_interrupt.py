"""Ctrl-C sent to ``dipa run``'s main process alone (as a scheduler does): the workers stop at
once, one line says what was kept and how to resume, and a second Ctrl-C prints no traceback."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def snapshot(root: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_sigint_to_the_main_process_stops_the_study_promptly_and_says_how_to_resume(tmp_path):
    out = tmp_path / "study"
    args = [sys.executable, "-m", "dipa_cli", "run", "--task", "reach", "--methods", "dipa,bc", "--iterations", "8",
            "--episodes", "3", "--runs", "2", "--test-episodes", "2", "--epochs", "50", "--workers", "2",
            "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    study = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)  # its own group: only the main process is signalled
    try:
        deadline = time.time() + 180
        while not list(out.glob("*/dipa/timing.json")) and time.time() < deadline:
            time.sleep(0.1)
        assert list(out.glob("*/dipa/timing.json")), "no step finished"
        sent = time.time()
        os.kill(study.pid, signal.SIGINT)
        time.sleep(0.2)
        os.kill(study.pid, signal.SIGINT)
        _, err = study.communicate(timeout=60)
        took = time.time() - sent
    finally:
        if study.poll() is None:
            os.killpg(study.pid, signal.SIGKILL)
            study.wait()
    assert study.returncode == 130 and took < 15, (study.returncode, took, err)
    assert "Traceback" not in err and "Error" not in err, err
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("interrupted: the workers were stopped; the ") and "run the same command again" in last
    before = snapshot(out)
    time.sleep(3)
    assert snapshot(out) == before  # no worker goes on writing
