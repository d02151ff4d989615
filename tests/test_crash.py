"""A writer killed with SIGKILL at any moment leaves a valid dataset with every committed episode
and a manifest that matches its files."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.dataset.verify import verify

CHILD = textwrap.dedent("""
    import os, sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from conftest import MODES, kill_at_replace, make_episode
    from dipa_cli.dataset import DatasetSpec, DipaDataset

    root, start, kill_at = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    spec = DatasetSpec("toy", {{}}, MODES, [0, 1, 2, 3], [f"s{{i}}" for i in range(7)],
                       ["dx", "dy", "dz", "dtheta"], fps=10)
    ds = DipaDataset.open(root, write=True) if os.path.exists(os.path.join(root, "meta")) \\
        else DipaDataset.create(root, spec)
    kill_at_replace(kill_at)
    rng = np.random.default_rng(start)
    for i in range(start, start + 10_000):
        ds.append_episode(make_episode(rng, length=int(rng.integers(5, 60)), seed=i))
        print(ds.num_episodes, flush=True)
""")


def run_child(root, start, kill_at_replace=0):
    script = CHILD.format(tests=os.path.dirname(__file__))
    return subprocess.Popen([sys.executable, "-c", script, str(root), str(start), str(kill_at_replace)],
                            stdout=subprocess.PIPE, text=True)


def check_after_kill(root, committed):
    assert verify(root).problems == []  # the manifest landed with the files, or not at all
    assert validate(root) == []
    ds = DipaDataset.open(root)
    # every episode reported committed is there; at most the one in flight beyond it
    assert committed <= ds.num_episodes <= committed + 1
    assert [e.index for e in ds.episodes()] == list(range(ds.num_episodes))
    return ds.num_episodes


@pytest.mark.parametrize("kill_at_replace", [1, 2, 3, 4, 5, 6, 7])
def test_kill_inside_a_commit(tmp_path, kill_at_replace):
    """The child kills itself at the n-th ``os.replace`` of its first append after
    creating the dataset — before, at and after the journal lands."""
    root = tmp_path / "ds"
    proc = run_child(root, 0)
    first = proc.stdout.readline()
    proc.kill(), proc.wait()
    assert first.strip() == "1"
    # on a loaded machine the first child may commit more than one episode before the kill lands
    committed = DipaDataset.open(root).num_episodes
    proc = run_child(root, 100, kill_at_replace=kill_at_replace)
    out = proc.stdout.read().split()
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    check_after_kill(root, int(out[-1]) if out else committed)


def test_kill_at_random_moments_then_continue(tmp_path):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    committed = 0
    for round_ in range(6):
        proc = run_child(root, 1000 * round_)
        lines = []
        while len(lines) < 3 + round_:
            lines.append(proc.stdout.readline())
        time.sleep(float(rng.uniform(0, 0.004)))
        proc.send_signal(signal.SIGKILL)
        rest = proc.stdout.read().split()
        proc.wait()
        committed = int((lines + rest)[-1])
        committed = check_after_kill(root, committed)
