"""The human operator with MuJoCo's real viewer on a virtual X display (Xvfb), keys pressed
through the window (xdotool): the collection records the presses and ends cleanly — exit 0,
the summary line and nothing after it — however it ends and whatever keys are still arriving.
A viewer torn down carelessly crashes only now and then, so the collection is repeated. And
what the overlay is given and draws: glyphs of MuJoCo's font only, lines that fit the window."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import virtual_display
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
    with virtual_display() as name:
        yield name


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


RECORD_OVERLAY = """
import json, runpy, sys
import mujoco.viewer

record, sys.argv = sys.argv[1], ["dipa", *sys.argv[2:]]
set_texts = mujoco.viewer.Handle.set_texts

def recording(self, texts):
    with open(record, "a") as out:
        out.write(json.dumps({"texts": texts[2:], "width": self.viewport.width}) + "\\n")
    set_texts(self, texts)

mujoco.viewer.Handle.set_texts = recording
runpy.run_module("dipa_cli", run_name="__main__")
"""
"""``python -c RECORD_OVERLAY FILE ARGS...``: ``dipa ARGS...`` with every overlay the real viewer is
given appended to FILE, with the width of the window's scene in pixels at that moment."""


def window_pixels(display, window) -> np.ndarray:
    """The window's pixels as X shows them, (height, width, 3)."""
    from PIL import ImageGrab

    where = dict(line.split("=") for line in xdotool(display, "getwindowgeometry", "--shell", window).stdout.split())
    x, y, width, height = (int(where[k]) for k in ("X", "Y", "WIDTH", "HEIGHT"))
    return np.asarray(ImageGrab.grab(bbox=(x, y, x + width, y + height), xdisplay=display).convert("RGB"))


def drawn_width(label: str, value: str, fontscale: int) -> int:
    """How many pixels wide MuJoCo's overlay draws this line (label column and value column) in
    MuJoCo's font at ``fontscale``: the rightmost lit column of it drawn offscreen."""
    import mujoco

    model = load_task("reach").make_env().unwrapped.model
    model.vis.global_.offwidth, model.vis.global_.offheight = 4000, 100
    gl = mujoco.GLContext(4000, 100)
    gl.make_current()
    try:
        context = mujoco.MjrContext(model, fontscale)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, context)
        rect = mujoco.MjrRect(0, 0, 4000, 100)
        mujoco.mjr_rectangle(rect, 0, 0, 0, 1)
        mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, rect, label, value, context)
        pixels = np.zeros((100, 4000, 3), np.uint8)
        mujoco.mjr_readPixels(pixels, None, rect, context)
        lit = np.flatnonzero(pixels.max(axis=(0, 2)) > 0)
        return int(lit[-1]) + 1 if lit.size else 0
    finally:
        gl.free()


def test_the_real_viewer_is_given_ascii_overlay_lines_that_fit_its_window(display, tmp_path):
    record = tmp_path / "overlay.jsonl"
    env = {key: value for key, value in os.environ.items() if key != "WAYLAND_DISPLAY"}
    env.update(DISPLAY=display, PYGLFW_LIBRARY_VARIANT="x11", HF_HUB_OFFLINE="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])))
    collection = subprocess.Popen([sys.executable, "-c", RECORD_OVERLAY, str(record), "collect", "--task", "reach",
                                   "--iter", "1", "--episodes", "1", "--option", "max_steps=200", "--operator",
                                   "human", "--dataset", str(tmp_path / "ds")],
                                  env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        window = find_window(display, collection)
        assert xdotool(display, "windowfocus", "--sync", window).returncode == 0
        press(display, "space", "Right", pause=1.0)
        screenshot = window_pixels(display, window)
        press(display, "Escape", pause=0)
        out, err = collection.communicate(timeout=60)
    finally:
        if collection.poll() is None:
            collection.kill()
            collection.wait()
    assert collection.returncode == 0, err
    shown = [json.loads(line) for line in record.read_text().splitlines()]
    assert any("press Space" in value for entry in shown for value in entry["texts"][1].split("\n"))
    assert any("you drive" in entry["texts"][1] for entry in shown)  # the episode's own overlay too
    lines = {(label, value) for entry in shown
             for label, value in zip(*(column.split("\n") for column in entry["texts"]))}
    # every character one of the font's glyphs (32-126); others render as empty boxes
    assert all(32 <= ord(c) <= 126 for line in lines for c in "".join(line)), sorted(lines)
    width = min(entry["width"] for entry in shown)
    # in MuJoCo's font at scale 150, which MuJoCo's viewer picks on a screen of ordinary pixel
    # density: wider than the viewer draws them on Xvfb (the controls line: 764 px here, 647 in
    # the window)
    for label, value in lines:
        assert drawn_width(label, value, 150) <= width, f"{label}: {value!r} runs past the window's {width} px"
    # and in the window's own pixels: in the rows of the overlay's labels (lit near the left edge)
    # the text ends well before the right edge, where a line too long would be cut
    rows = screenshot[:, :40].max(axis=(1, 2)) > 60
    lit = np.flatnonzero(screenshot[rows].max(axis=(0, 2)) > 60)
    assert rows.sum() >= 20 and lit[-1] < screenshot.shape[1] - 20, (lit[-1], screenshot.shape)
