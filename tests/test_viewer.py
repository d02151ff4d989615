"""The human operator with MuJoCo's real viewer on a virtual X display (Xvfb), keys pressed
through the window (xdotool): the collection records the presses and ends cleanly — exit 0,
the summary line and nothing after it — however it ends and whatever keys are still arriving.
A viewer torn down carelessly crashes only now and then, so the collection is repeated."""

import os
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dipa_cli.dataset import DipaDataset
from dipa_cli.dataset.validate import validate
from dipa_cli.rollout.seeding import episode_seed
from dipa_cli.tasks.registry import load_task

REPO = Path(__file__).resolve().parents[1]
REPETITIONS = 5

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("Xvfb") is None, reason="needs Xvfb (Debian: apt-get install xvfb)"),
    pytest.mark.skipif(shutil.which("xdotool") is None, reason="needs xdotool (Debian: apt-get install xdotool)"),
]


@pytest.fixture(scope="module")
def display():
    """A fresh X server on a free display number; its name, e.g. ":3"."""
    read, write = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", "1280x900x24", "-nolisten", "tcp",
                               "-noreset"], pass_fds=(write,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    try:
        ready, _, _ = select.select([read], [], [], 30)
        number = os.read(read, 32).decode().strip() if ready else ""
        if not number:
            pytest.fail("Xvfb did not start within 30 s")
        yield f":{number}"
    finally:
        os.close(read)
        server.terminate()
        server.wait(timeout=10)


def initial_state(episode):
    env = load_task("reach", max_steps=200).make_env()
    state, _ = env.reset(seed=episode_seed(0, "collect", 1, episode)[0])
    env.close()
    return state


def xdotool(display, *args, timeout=30):
    return subprocess.run(["xdotool", *args], env={**os.environ, "DISPLAY": display}, capture_output=True,
                          text=True, timeout=timeout)


def press(display, *keys, pause=0.5):
    """Press ``keys`` in the focused window, then let the 10 Hz control loop take them in."""
    xdotool(display, "key", *keys)
    time.sleep(pause)


def wait_for_episodes(root, count, collection):
    """Until ``count`` episodes are committed: the control loop has taken every key pressed so far."""
    deadline = time.monotonic() + 60
    while DipaDataset.open(root).num_episodes < count:
        assert collection.poll() is None and time.monotonic() < deadline, f"episode {count - 1} did not end"
        time.sleep(0.1)


def find_window(display, collection, seconds=180):
    """The id of the collection's MuJoCo window. xdotool's search fails outright (BadWindow) when
    a window it inspects vanishes meanwhile, as the previous repetition's may: search again."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert collection.poll() is None, f"the collection ended before its window appeared: {collection.communicate()}"
        found = xdotool(display, "search", "--onlyvisible", "--name", "^MuJoCo", timeout=30)
        if found.returncode == 0 and found.stdout.split():
            return found.stdout.split()[0]
        time.sleep(0.2)
    pytest.fail(f"no MuJoCo window within {seconds} s")


def start_collection(display, root):
    env = {key: value for key, value in os.environ.items() if key != "WAYLAND_DISPLAY"}
    env.update(DISPLAY=display, PYGLFW_LIBRARY_VARIANT="x11", HF_HUB_OFFLINE="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])))
    # max_steps: an episode whose ending key got lost still ends, after 20 s
    return subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "dipa_cli", "collect", "--task", "reach",
                             "--iter", "1", "--episodes", "3", "--option", "max_steps=200", "--operator", "human",
                             "--operator-option", "operator_id=tester", "--dataset", str(root)],
                            env=env, cwd=root.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("ending", ["ESCAPE", "close"])
def test_a_viewer_collection_records_the_keys_and_ends_cleanly(display, tmp_path, ending):
    for repetition in range(REPETITIONS):
        root = tmp_path / f"ds{repetition}"
        collection = start_collection(display, root)
        try:
            window = find_window(display, collection)
            assert xdotool(display, "windowfocus", "--sync", window).returncode == 0
            # episode 0 starts on Space and ends on Escape once the control loop runs (the first
            # frames can take seconds; keys pressed after Space count for the episode)
            press(display, "space", "Escape", pause=0)
            wait_for_episodes(root, 1, collection)
            # episode 1: a botched start thrown away with Backspace (MuJoCo's own reset of the
            # scene), then on Space again two steps right and one up (=, then 9 and 8: +θ and −θ,
            # which reach has not) by hand, ENTER for the automatic press (a second apart: in one
            # control step with ENTER a RIGHT would not count), keys the automation ignores, Escape
            press(display, "space", "Left", "Up")
            press(display, "BackSpace", pause=1.0)
            press(display, "space", "Right")
            press(display, "Right", "equal", "9", "8", pause=1.0)
            press(display, "Return")
            press(display, "Right", "Right", "Escape", pause=0)
            wait_for_episodes(root, 2, collection)
            # episode 2: ended by Escape or by closing the window (the viewer's Ctrl-Q), keys still coming
            press(display, "space", pause=1.0)
            press(display, "Escape" if ending == "ESCAPE" else "ctrl+q", "Right", "Left", "Right", pause=0)
            out, err = collection.communicate(timeout=60)
        finally:
            if collection.poll() is None:
                collection.kill()
                collection.wait()
        assert collection.returncode == 0, f"repetition {repetition}: exit {collection.returncode}\n{err}"
        assert out.splitlines() == [out.strip()] and out.startswith(f"{root}: iteration 1: 3 episodes, ")
        # stderr holds the progress bar and each episode's burden figures and nothing else (no X
        # error, no crash report)
        lines = [part for part in err.replace("\r", "\n").splitlines() if part.strip()
                 and not part.startswith("collect iter 1:")]
        burden = [line for line in lines if line.startswith("episode ")]
        assert lines == burden and len(burden) == 3, f"repetition {repetition}: {lines}"

        assert validate(root) == []
        ds = DipaDataset.open(root)
        assert ds.num_episodes == 3 and ds.episodes_meta[1]["operator"] == {"kind": "human", "id": "tester"}
        keyed = ds.episodes()[1]
        by_hand = keyed.mode == 0
        assert len(keyed) < 200 and keyed.mode.tolist() == sorted(keyed.mode.tolist())  # Escape, after ENTER
        assert by_hand.sum() >= 2 and (~by_hand).any()
        assert keyed.action[by_hand].sum(axis=0).tolist() == [2.0, 0.0, 1.0]  # RIGHT twice, EQUAL once
        assert np.array_equal(keyed.state[0], initial_state(1))  # the redo starts from the episode's scene
