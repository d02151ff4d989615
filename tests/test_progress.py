"""Progress on stderr: training shows its epochs, loss and patience on a terminal and nothing
otherwise; no bar shows a rate before a second and a few items have passed, and a resumed
count is not taken for speed."""

import fcntl
import io
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

from click.testing import CliRunner

from dipa_cli.cli import cli
from dipa_cli.cli.progress import ProgressBar
from dipa_cli.cli.run_cmd import shorten

ROOT = Path(__file__).resolve().parents[1]


def on_a_terminal(args: list[str], cwd: Path) -> str:
    """``dipa ARGS`` with stderr on a pseudo-terminal 150 columns wide; what it wrote there."""
    controller, terminal = pty.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 150, 0, 0))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    process = subprocess.Popen([sys.executable, "-m", "dipa_cli", *args], cwd=cwd, env=env,
                               stdout=subprocess.DEVNULL, stderr=terminal)
    os.close(terminal)
    written = b""
    while True:
        try:
            chunk = os.read(controller, 4096)
        except OSError:  # the terminal closed with the process
            break
        if not chunk:
            break
        written += chunk
    assert process.wait(timeout=120) == 0, written.decode()
    os.close(controller)
    return written.decode().replace("\r", "\n")


def test_train_shows_epochs_loss_and_patience_on_a_terminal_only(tmp_path):
    runner = CliRunner()
    assert runner.invoke(cli, ["collect", "--task", "reach", "--iter", "1", "--episodes", "4", "--dataset",
                               str(tmp_path / "ds")]).exit_code == 0
    train = ["train", "--dataset", "ds", "--iter", "1", "--seeds", "2", "--epochs", "30", "--patience", "5",
             "--device", "cpu"]
    shown = on_a_terminal(train, tmp_path)
    lines = [line for line in shown.splitlines() if line.startswith("train ") and "loss " in line]
    assert any(line.startswith("train action:") and "/30 " in line for line in lines), shown
    assert any(line.startswith("train mode:") for line in lines), shown
    assert all("validation " in line and "patience " in line and "/5" in line and "2/2 seeds training" in line
               for line in lines), lines
    piped = runner.invoke(cli, [*train[:2], str(tmp_path / "ds"), *train[3:]])
    assert piped.exit_code == 0 and "patience" not in piped.stderr and "train action" not in piped.stderr


def test_no_rate_before_a_second_and_a_few_items_and_a_resumed_count_is_no_speed():
    stream = io.StringIO()
    bar = ProgressBar(total=1000, initial=500, unit="step", file=stream, mininterval=0)
    bar.update(2)
    assert "step/s" not in str(bar) and "<" not in str(bar)  # neither a rate nor a time left
    bar.start_t -= 2  # two seconds later, ten steps done since the resumed 500
    bar.update(8)
    rate = float(str(bar).split("step/s")[0].split()[-1])
    assert 4 < rate < 6  # 10 steps in about 2 s, not 510
    bar.close()


def test_a_run_status_keeps_its_start_and_its_end():
    message = "pick_place_dipa_n_objects-1_pace-fast_threshold-xl_seed-0 iter 3 evaluate"
    short = shorten(message, 60)
    assert len(short) == 60 and short.startswith("pick_place_dipa") and short.endswith("iter 3 evaluate")
    assert shorten("short", 60) == "short"
