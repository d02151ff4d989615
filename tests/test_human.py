"""The human operator without a screen: scripted key presses → command → disturbance → step →
record; the viewer path with a stand-in for MuJoCo's window; the viewer refused where no window
can open; the replay operator. The real window is in test_viewer.py."""

import contextlib
import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import tree_digest
from dipa_cli import limits
from dipa_cli.cli import cli
from dipa_cli.dataset import DipaDataset
from dipa_cli.errors import DipaError
from dipa_cli.operators import OperatorConfigError, human, load_operator
from dipa_cli.operators.human import default_key_map
from dipa_cli.rollout.collect import CollectConfig, collect
from dipa_cli.rollout.seeding import episode_seed
from dipa_cli.tasks.registry import load_task


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def initial_state(iteration, episode, seed=0):
    env = load_task("reach").make_env()
    state, _ = env.reset(seed=episode_seed(seed, "collect", iteration, episode)[0])
    env.close()
    return state


def presses_to_button(state, episode=0):
    """What a person watching the scene presses: 1 cm per press, two presses per step, towards
    the button; then ENTER for the automatic press. Returns (events, step of ENTER)."""
    events, steps = [], 0
    for axis, (plus, minus) in ((0, ("RIGHT", "LEFT")), (1, ("UP", "DOWN"))):
        offset = state[3 + axis] - state[axis]
        n = int(round(abs(offset)))
        key = plus if offset > 0 else minus
        events += [{"episode": episode, "step": 0, "key": key, "repeat": (n + 1) // 2},
                   {"episode": episode, "step": 0, "key": key, "repeat": n // 2}]
        steps = max(steps, (n + 1) // 2)
    return events + [{"episode": episode, "step": steps, "key": "ENTER"}], steps


def commands(events, steps):
    """The command of each step: the sum of that step's presses, 1 cm each."""
    unit = {"RIGHT": (0, 1), "LEFT": (0, -1), "UP": (1, 1), "DOWN": (1, -1)}
    out = np.zeros((steps, 3), np.float32)
    for e in events:
        if e["key"] in unit:
            axis, sign = unit[e["key"]]
            out[e["step"]:e["step"] + e.get("repeat", 1), axis] += sign
    return out


def test_scripted_presses_are_recorded_as_a_human_demonstration(tmp_path):
    events, enter = presses_to_button(initial_state(1, 0))
    (tmp_path / "events.json").write_text(json.dumps(events))
    root = tmp_path / "ds"
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--episodes", 1, "--dataset", root,
                         "--operator", "human", "--operator-option", f"events={tmp_path / 'events.json'}",
                         "--operator-option", "operator_id=alice")
    assert code == 0, err
    ds = DipaDataset.open(root)
    ep, entry = ds.episodes()[0], ds.episodes_meta[0]
    # printed after the episode: the person's burden
    assert f"episode 1/1: success, {len(ep)} steps, {enter} manual, 1 switches, " in err
    assert entry["operator"] == {"kind": "human", "id": "alice"} and entry["success"]
    # the burden figures: manual steps, mode switches, episode time
    assert entry["manual_steps"] == enter and entry["mode_switches"] == 1 and entry["duration_s"] > 0
    assert ep.mode.tolist() == [0] * enter + [1] * (len(ep) - enter)
    assert np.array_equal(ep.action[:enter], commands(events, enter))
    assert not ep.disturbance.any()  # Σ_1 = 0


def test_disturbance_is_added_to_the_persons_command_on_manual_steps_only(tmp_path):
    root = tmp_path / "ds"
    first, _ = presses_to_button(initial_state(1, 0))
    second, enter = presses_to_button(initial_state(2, 0))
    (tmp_path / "1.json").write_text(json.dumps(first))
    (tmp_path / "2.json").write_text(json.dumps(second))
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=1, operator="human",
                          operator_options={"events": str(tmp_path / "1.json")}))
    with DipaDataset.open(root, write=True) as ds:
        ds.set_sigma(2, [0.01, 0.01, 0.01], full_covariance=False, provenance={"source": "manual"})
    collect(CollectConfig(task="reach", iteration=2, dataset=root, episodes=1, operator="human",
                          operator_options={"events": str(tmp_path / "2.json"), "operator_id": "bob"}))
    ep = DipaDataset.open(root).episodes([2])[0]
    manual = ep.mode == 0
    assert np.all(np.abs(ep.disturbance[manual]).sum(axis=1) > 0)
    assert not ep.disturbance[~manual].any()
    # the label is the person's clean command: whole presses of 1 cm
    assert np.array_equal(ep.action[manual], np.round(ep.action[manual]))
    # what moved the fingertip was command + ε
    moved = np.diff(ep.state[: enter + 1, :2], axis=0)
    assert np.allclose(moved, ep.executed_action[:enter, :2], atol=0.05)


def test_escape_ends_the_episode_and_auto_modes_ignore_motion(tmp_path):
    events = [{"step": 0, "key": "RIGHT"}, {"step": 1, "key": "ENTER"}, {"step": 1, "key": "ENTER"},
              {"step": 1, "key": "RIGHT"}, {"step": 2, "key": "ESCAPE"}, {"episode": 1, "step": 0, "key": "ESCAPE"}]
    summary = collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "ds", episodes=3,
                                    operator="human", operator_options={"events": events}))
    assert summary.episodes == 3
    ep, second, third = DipaDataset.open(tmp_path / "ds").episodes()
    assert (len(ep), len(second), len(third)) == (3, 1, 40)  # the third: no presses, to the step limit
    assert ep.mode.tolist() == [0, 1, 1]  # two ENTERs in one step advance one mode
    assert ep.action[0].tolist() == [1.0, 0.0, 0.0]
    assert ep.action[1].tolist() == [0.0, 0.0, -2.0]  # the automation drives; RIGHT is ignored


def test_the_viewer_shows_mode_iteration_and_sigma_and_takes_keys(tmp_path, monkeypatch):
    """MuJoCo's passive viewer replaced by a stand-in that presses keys as a person would."""
    import mujoco.viewer


    shown = []
    # a person's keys during each sync of the window (the first when it opens, the second while
    # the episode waits for Space); then the person closes the window
    keys = [[], [32], [262, 262], [257], [], []]  # SPACE, RIGHT RIGHT, ENTER

    def launch_passive(model, data, *, key_callback, **panels):
        assert model.nq == 3  # the reach scene
        assert panels == {"show_left_ui": False, "show_right_ui": False}  # the scene, not MuJoCo's panels
        return SimpleNamespace(set_texts=lambda texts: shown.append(texts[3]), is_running=lambda: bool(keys),
                               sync=lambda: [key_callback(k) for k in keys.pop(0)], close=lambda: None,
                               m=model, d=data, cam=mujoco.MjvCamera(), lock=contextlib.nullcontext)

    monkeypatch.setattr(mujoco.viewer, "launch_passive", launch_passive)
    monkeypatch.setattr(human, "screen_problem", lambda: None)  # the stand-in needs no screen
    root = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=2, operator="human"))
    ep = DipaDataset.open(root).episodes()[0]
    assert DipaDataset.open(root).num_episodes == 1  # closing the window ended the collection
    assert ep.action[0].tolist() == [2.0, 0.0, 0.0] and ep.mode.tolist() == [0, 1, 1, 1]
    assert 0.25 < DipaDataset.open(root).episodes_meta[0]["duration_s"] < 1.0  # 10 Hz
    assert shown[0].startswith("0 reach\nmanual: you drive\n1\n0, 0, 0\n")
    automatic = [text.split("\n") for text in shown if text.startswith("1 press\nautomatic: watch")]
    assert automatic and all(rows[5] == "drives delta.x +0, delta.y +0, delta.z -2" for rows in automatic)
    assert "10 steps/s" == shown[0].split("\n")[6]


def test_bad_operator_options_are_one_line_and_create_nothing(tmp_path):
    (tmp_path / "events.json").write_text(json.dumps([{"step": 0, "key": "PG_DOWN"}]))
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "ds", "--operator",
                       "human", "--operator-option", f"events={tmp_path / 'events.json'}")
    assert code == 2 and "unknown key 'PG_DOWN'" in err and err.count("\n") == 1
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "ds", "--operator",
                       "human", "--operator-option", "speed=3")
    assert code == 2 and "operator 'human'" in err and "speed" in err
    for rate in ("0", "1000", "fast"):
        code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "ds", "--operator",
                           "human", "--operator-option", f"rate_hz={rate}")
        assert code == 2 and "rate_hz must be a number of steps per second" in err and err.count("\n") == 1
    assert not (tmp_path / "ds").exists()


def test_without_a_screen_the_viewer_is_refused_in_one_line_before_any_write(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    human = ("--operator", "human", "--operator-option", "operator_id=alice")
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "new", *human)
    assert code == 2 and err.startswith("error: human operator: ") and err.count("\n") == 1
    assert "DISPLAY" in err and "--operator-option events=FILE" in err  # GLFW's reason and the way out
    assert not (tmp_path / "new").exists()
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "old", episodes=1))
    before = tree_digest(tmp_path / "old")
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "old", *human)
    assert code == 2 and "events=FILE" in err
    assert tree_digest(tmp_path / "old") == before


def test_every_default_key_is_on_every_laptop_and_free_of_the_viewers_own_shortcuts():
    for task in (load_task("reach"), load_task("pick_place", n_objects=1)):
        keys = default_key_map(task, step=1.0)
        assert set(keys) <= human.LAPTOP_KEYS
        assert set(keys) & human.VIEWER_KEYS == {"BACKSPACE"}  # its reset is undone by the redo
        assert {"PAGE_UP", "PAGE_DOWN", "INSERT", "DELETE", "HOME", "END"}.isdisjoint(keys)
        assert not any(key.startswith(("KP_", "F")) for key in keys)
        assert {control: human.keys_of(keys, control) for control in human.CONTROLS} == {
            "next_mode": ["ENTER"], "end_episode": ["ESCAPE"], "discard": ["BACKSPACE"], "start": ["SPACE"]}
    # each default key is one GLFW code of MuJoCo's viewer, and `dipa operators` names each
    assert all(list(human.GLFW_KEYS.values()).count(key) == 1 for key in keys)
    help_keys = " ".join(key for key, _ in human.KEY_HELP).replace("(", " ").replace(")", " ").split()
    assert set(keys) <= set(help_keys)


def test_key_maps():
    keys = default_key_map(load_task("pick_place", n_objects=1), step=0.5)
    assert keys["9"].tolist() == [0, 0, 0, 0.5] and keys["MINUS"].tolist() == [0, 0, -0.5, 0]
    odd = SimpleNamespace(name="odd", action_names=("torque.0",))
    with pytest.raises(OperatorConfigError, match="no default key for action 'torque.0'"):
        default_key_map(odd, step=1.0)


def pressed(operator, *keys):
    """The command and the next mode after one control step with ``keys`` pressed."""
    operator.source = human.ScriptedEvents([{"step": operator._step, "key": key} for key in keys])
    mode = operator.next_mode(np.zeros(5), 0)
    return operator.act(np.zeros(5), 0).tolist(), mode, operator.done()


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_a_key_map_file_changes_the_default_keys_one_by_one(tmp_path, suffix):
    task = load_task("reach")
    path = tmp_path / f"keys{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps({"UP": {"delta.z": 0.5}, "END": "end_episode",
                                    "KP_1": {"delta.x": 1, "delta.y": -1}}))
    else:
        path.write_text('END = "end_episode"\n[UP]\n"delta.z" = 0.5\n[KP_1]\n"delta.x" = 1\n"delta.y" = -1\n')
    operator = load_operator("human", task, keys=str(path), events=[])
    operator.reset(np.zeros(5), rng=np.random.default_rng())
    assert pressed(operator, "UP") == ([0.0, 0.0, 0.5], 0, False)  # rebound
    assert pressed(operator, "KP_1", "RIGHT") == ([2.0, -1.0, 0.0], 0, False)  # new, and a default kept
    assert pressed(operator, "ENTER")[1] == 1
    assert pressed(operator, "END")[2]  # the control on a second key; ESCAPE keeps it too
    assert human.keys_of(operator.key_map, "end_episode") == ["ESCAPE", "END"]


@pytest.mark.parametrize("content, message", [
    ({"UP": {"delta.w": 1}}, "UP names 'delta.w', not actions of reach (delta.x, delta.y, delta.z)"),
    ({"PG_UP": {"delta.z": 1}}, "unknown key 'PG_UP'; keys: "),
    ({"END": "stop"}, "END names 'stop', not a control (next_mode, end_episode, discard, start)"),
    ({"UP": 1.5}, "UP must name a control"),
    ({"UP": {"delta.z": "fast"}}, "UP moves delta.z by 'fast', not a finite number"),
    ({"ESCAPE": {"delta.z": 1}}, "leaves end_episode without a key"),
    (["UP"], "expected an object of KEY: command"),
    ("{not json", "is not valid JSON"),
    ('{"UP": {"delta.z": 1e999}}', "is not valid JSON"),
])
def test_a_bad_key_map_is_one_line_naming_the_file_and_writes_nothing(tmp_path, content, message):
    path = tmp_path / "keys.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "ds", "--operator", "human",
                       "--operator-option", f"keys={path}", "--operator-option", "events=[]")
    assert code == 2 and err.count("\n") == 1 and message in err and str(path) in err, err
    assert not (tmp_path / "ds").exists()


def test_key_map_and_events_files_are_read_as_untrusted(tmp_path):
    task = load_task("reach")
    big = tmp_path / "big.json"
    big.write_text(" " * (limits.MAX_KEY_MAP_BYTES + 1) + "{}")
    with pytest.raises(DipaError, match="refused unread"):
        load_operator("human", task, keys=str(big), events=[])
    (tmp_path / "real.json").write_text("{}")
    (tmp_path / "link.json").symlink_to(tmp_path / "real.json")
    with pytest.raises(DipaError, match="symbolic link"):
        load_operator("human", task, keys=str(tmp_path / "link.json"), events=[])
    (tmp_path / "bad.toml").write_text("UP = [")
    with pytest.raises(OperatorConfigError, match="bad.toml is not valid TOML"):
        load_operator("human", task, keys=str(tmp_path / "bad.toml"), events=[])
    soil_like = SimpleNamespace(name="odd", action_names=("torque.0",), fps=10)
    (tmp_path / "controls.json").write_text(json.dumps({"END": "end_episode"}))
    with pytest.raises(OperatorConfigError, match="no key moves"):
        load_operator("human", soil_like, keys=str(tmp_path / "controls.json"), events=[])
    # a repeat that would expand to billions of presses is refused before it is expanded
    for event, message in (({"step": 0, "key": "UP", "repeat": 10**9}, "repeat must be an integer from 0"),
                           ({"step": -1, "key": "UP"}, "step must be an integer from 0"),
                           ({"step": 0, "key": ["UP"]}, "unknown key ['UP']")):
        with pytest.raises(OperatorConfigError, match=re.escape(message)):
            load_operator("human", task, events=[event])
    many = [{"episode": e, "step": 0, "key": "UP", "repeat": limits.MAX_EPISODE_FRAMES} for e in range(2)]
    with pytest.raises(OperatorConfigError, match="more than 1000000 presses"):
        load_operator("human", task, events=many)


def test_replay_reproduces_a_recorded_episode(tmp_path):
    source = tmp_path / "source"
    collect(CollectConfig(task="reach", iteration=1, dataset=source, episodes=3))
    copy = tmp_path / "copy"
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--episodes", 3, "--dataset", copy,
                       "--operator", "replay", "--operator-option", f"dataset={source}")
    assert code == 0, err
    original, replayed = DipaDataset.open(source).episodes(), DipaDataset.open(copy).episodes()
    assert len(replayed) == 3
    for a, b in zip(original, replayed):
        assert np.array_equal(a.state, b.state) and np.array_equal(a.action, b.action)
        assert np.array_equal(a.mode, b.mode)
    assert DipaDataset.open(copy).episodes_meta[0]["operator"] == {"kind": "replay", "id": "replay:source"}
    code, _, err = run("collect", "--task", "reach", "--iter", 1, "--dataset", tmp_path / "x",
                       "--operator", "replay", "--operator-option", f"dataset={source}", "--operator-option",
                       "episode=5")
    assert code == 2 and "has episodes 0..2, not 5" in err


def test_backspace_throws_the_episode_away_and_redoes_the_same_scene(tmp_path):
    botched = [{"step": 0, "key": "LEFT", "repeat": 3}, {"step": 3, "key": "BACKSPACE"}]
    redo, enter = presses_to_button(initial_state(1, 0), episode=1)  # attempts count: the redo is episode 1
    second = [{"episode": 2, "step": 0, "key": "ESCAPE"}]
    summary = collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "ds", episodes=2,
                                    operator="human", operator_options={"events": botched + redo + second}))
    assert summary.episodes == 2
    ds = DipaDataset.open(tmp_path / "ds")
    kept, ended = ds.episodes()
    assert ds.num_episodes == 2 and summary.frames == len(kept) + len(ended) == ds.num_frames
    assert np.array_equal(kept.state[0], initial_state(1, 0))  # the botched episode's scene again
    assert np.array_equal(kept.action[:enter], commands(redo, enter))  # nothing of the LEFTs
    assert ds.episodes_meta[0]["success"] and len(ended) == 1
    assert np.array_equal(ended.state[0], initial_state(1, 1))


def viewer_stand_in(monkeypatch, keys, shown):
    """MuJoCo's passive viewer replaced by one that presses ``keys`` (a list per sync) and
    keeps each overlay shown as a {label: value} dict in ``shown``."""
    import mujoco.viewer

    def show(texts):
        shown.append(dict(zip(texts[2].split("\n"), texts[3].split("\n"))))

    def launch_passive(model, data, *, key_callback, **panels):
        return SimpleNamespace(set_texts=show, is_running=lambda: bool(keys),
                               sync=lambda: [key_callback(k) for k in keys.pop(0)], close=lambda: None,
                               m=model, d=data, cam=mujoco.MjvCamera(), lock=contextlib.nullcontext)

    monkeypatch.setattr(mujoco.viewer, "launch_passive", launch_passive)
    monkeypatch.setattr(human, "screen_problem", lambda: None)


def test_each_episode_waits_for_space_and_runs_at_the_persons_rate(tmp_path, monkeypatch):
    shown = []
    # while waiting: RIGHT (dropped), then SPACE RIGHT (counts for step 0); RIGHT at step 1, ESCAPE
    # at step 2; then, while the second episode waits, the person closes the window
    keys = [[], [262], [], [32, 262], [], [262], [256], []]
    viewer_stand_in(monkeypatch, keys, shown)
    root = tmp_path / "ds"
    summary = collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=3, operator="human",
                                    operator_options={"rate_hz": 4}))
    ds = DipaDataset.open(root)
    assert summary.episodes == ds.num_episodes == 1  # closed while waiting: nothing more recorded
    ep = ds.episodes()[0]
    assert ep.action[:, 0].tolist() == [1.0, 1.0, 0.0] and not ep.action[:, 1:].any()
    assert 0.4 < ds.episodes_meta[0]["duration_s"] < 1.2  # 3 steps at 4 Hz, not the task's 10
    waiting = ["press Space" in text["role"] for text in shown]
    assert waiting[1:4] == [True] * 3 and waiting[4:7] == [False] * 3 and waiting[7]
    steps = shown[4:7]
    assert all(text["step rate"] == "4 steps/s (task: 10)" for text in steps)
    assert all(text["automation"] == "after Enter: press (automatic)" for text in steps)
    assert steps[0]["eps, last manual step"] == "-" and steps[1]["eps, last manual step"] == "+0, +0, +0"  # Σ_1 = 0


def test_wait_false_starts_at_once(tmp_path, monkeypatch):
    viewer_stand_in(monkeypatch, [[], [262], [], [256], []], shown := [])  # RIGHT before the first step counts
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "ds", episodes=1, operator="human",
                          operator_options={"wait": False}))
    assert DipaDataset.open(tmp_path / "ds").episodes()[0].action[0].tolist() == [1.0, 0.0, 0.0]
    assert not any("press Space" in text["role"] for text in shown)


def test_the_overlay_shows_the_disturbance_injected_on_the_last_manual_step(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    collect(CollectConfig(task="reach", iteration=1, dataset=root, episodes=1))
    with DipaDataset.open(root, write=True) as ds:
        ds.set_sigma(2, [0.04, 0.04, 0.04], full_covariance=False, provenance={"source": "manual"})
    viewer_stand_in(monkeypatch, [[], [32], [262], [], [256], []], shown := [])
    collect(CollectConfig(task="reach", iteration=2, dataset=root, episodes=1, operator="human"))
    ep = DipaDataset.open(root).episodes([2])[0]
    assert len(ep) == 3 and ep.disturbance.any()
    steps = shown[2:5]
    assert steps[0]["eps, last manual step"] == "-"
    for t in (1, 2):
        assert steps[t]["eps, last manual step"] == ", ".join(f"{v:+.3g}" for v in ep.disturbance[t - 1])
    assert steps[0]["disturbance sigma"] == "0.2, 0.2, 0.2"


def test_the_viewer_takes_the_keys_of_a_key_map_file_and_shows_them(tmp_path, monkeypatch):
    (tmp_path / "keys.json").write_text(json.dumps({"KP_ENTER": "start", "END": "end_episode"}))
    # while waiting: RIGHT (dropped), KP_ENTER starts; RIGHT at step 0, END at step 1; then the window closes
    viewer_stand_in(monkeypatch, [[], [262], [335], [262], [269], []], shown := [])
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "ds", episodes=2, operator="human",
                          operator_options={"keys": str(tmp_path / "keys.json")}))
    [ep] = DipaDataset.open(tmp_path / "ds").episodes()
    assert ep.action.tolist() == [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    assert shown[0]["keys"] == "Right Left Up Down = - move"
    assert shown[0]["controls"] == "Enter: next mode; Esc/END: end episode; Backspace: discard; Space/KP_ENTER: start"


def test_the_overlay_is_ascii_its_lines_fit_and_a_discarded_episode_is_said_to_be(tmp_path, monkeypatch):
    # SPACE, RIGHT, then BACKSPACE discards episode 0; while the redo waits the overlay says so;
    # SPACE, ESCAPE ends the redo; the window closes while the next one waits
    viewer_stand_in(monkeypatch, [[], [32], [262], [259], [], [32], [256], []], shown := [])
    collect(CollectConfig(task="reach", iteration=1, dataset=tmp_path / "ds", episodes=3, operator="human"))
    assert DipaDataset.open(tmp_path / "ds").num_episodes == 1
    assert all(label.isascii() and value.isascii() for text in shown for label, value in text.items())
    assert all(len(label) + len(value) <= 90 for text in shown for label, value in text.items())
    notes = [text["last episode"] for text in shown]
    assert notes[0] == "-" and "0 discarded: nothing of it recorded, its scene again" in notes
    assert notes[-1] == "1 ended and recorded"
    assert shown[0]["disturbance sigma"] == "0, 0, 0"
