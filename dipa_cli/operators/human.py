"""A person as the operator: keys for motion, one key for "next mode", one to end the episode,
one to throw the episode away and redo it; each episode starts when the person presses Space.

    dipa collect --task reach --iter 1 --episodes 5 --operator human --operator-option operator_id=alice
    dipa collect --task reach --iter 1 --episodes 5 --operator human --operator-option rate_hz=5
    dipa collect --task reach --iter 1 --operator human --operator-option events=presses.json

In manual modes the person's command is executed, plus the injected disturbance; in automatic
modes the automation drives and the person only watches and presses "next mode" when it is
time. Key presses come from an input source:

- ``ViewerKeyboard`` (default): MuJoCo's passive viewer window; the loop runs in real time at
  ``rate_hz`` control steps per second (default the task's fps; fewer give a person more time
  per step, the recorded steps are the same) and the window shows the mode, the iteration,
  the disturbance level and the ε added on the last manual step, what the automation does
  (or, in a manual mode, which mode Enter switches to) and the step rate. Before each episode
  the scene waits until Space is pressed (``wait=false``: episodes start at once).
- ``ScriptedEvents`` (``events=FILE``): a JSON list of presses, for tests and headless runs,
  ``[{"episode": 0, "step": 3, "key": "RIGHT", "repeat": 4}, {"step": 9, "key": "ENTER"}]``
  (``episode`` defaults to 0 and counts attempts, a discarded one included; ``repeat`` presses
  the key on that many consecutive steps). Scripted episodes start at once.

Both go through the same key map. The default map suits tasks whose actions are position
deltas (names ending in x, y, z, theta): each press moves ``step`` action units along an
axis, presses between two control steps add up, and the sum is clipped to the action space.
``keys=FILE`` replaces it: ``{"RIGHT": {"delta.x": 1.0}, ...}``.

| key                   | command                      |
|-----------------------|------------------------------|
| RIGHT / LEFT          | +x / −x                      |
| UP / DOWN             | +y / −y                      |
| PAGE_UP / PAGE_DOWN   | +z / −z                      |
| INSERT / DELETE       | +theta / −theta (open/close) |
| ENTER                 | next mode of the cycle       |
| END                   | end the episode (the next one starts) |
| BACKSPACE             | throw this episode away and redo it (same scene; nothing of it is recorded) |
| SPACE                 | start the episode (while the window says "press Space") |

Closing the window ends the episode and the collection (as Ctrl-C in the terminal does);
every finished episode is kept; closing it while waiting for Space records nothing more.
"""

from __future__ import annotations

import abc
import getpass
import json
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import OperatorConfigError

NEXT_MODE, END, DISCARD, START = "ENTER", "END", "BACKSPACE", "SPACE"
CONTROL_KEYS = frozenset({NEXT_MODE, END, DISCARD, START})
AXIS_KEYS = {"x": ("RIGHT", "LEFT"), "y": ("UP", "DOWN"), "z": ("PAGE_UP", "PAGE_DOWN"),
             "theta": ("INSERT", "DELETE")}
# GLFW key codes, as MuJoCo's viewer passes them to ``key_callback``.
GLFW_KEYS = {32: "SPACE", 257: "ENTER", 259: "BACKSPACE", 260: "INSERT", 261: "DELETE", 262: "RIGHT",
             263: "LEFT", 264: "DOWN", 265: "UP", 266: "PAGE_UP", 267: "PAGE_DOWN", 269: "END"}
KEY_NAMES = frozenset(GLFW_KEYS.values())
# What ``dipa operators`` shows of the keys (the module docstring has the same table).
KEY_HELP = (("arrows", "move ±x (RIGHT/LEFT), ±y (UP/DOWN)"), ("PAGE_UP / PAGE_DOWN", "move ±z"),
            ("INSERT / DELETE", "move ±theta (open/close)"), ("ENTER", "next mode of the cycle"),
            ("END", "end the episode"), ("BACKSPACE", "throw the episode away and redo it"),
            ("SPACE", "start the episode"))


def _axis(action_name: str) -> str | None:
    name = action_name.lower()
    for prefix in ("delta.", "delta_", "d"):
        if name.startswith(prefix) and name[len(prefix):] in AXIS_KEYS:
            return name[len(prefix):]
    return None


def default_key_map(task, step: float) -> dict[str, np.ndarray]:
    """Key name → action vector of one press, for position-delta actions."""
    keys = {}
    for i, name in enumerate(task.action_names):
        axis = _axis(name)
        if axis is None:
            raise OperatorConfigError(f"human operator: no default key for action {name!r} of task "
                                      f"{task.name}; give a key map with keys=FILE")
        plus, minus = AXIS_KEYS[axis]
        for key, sign in ((plus, 1.0), (minus, -1.0)):
            keys.setdefault(key, np.zeros(len(task.action_names), np.float32))[i] = sign * step
    return keys


def load_key_map(path: str | Path, task) -> dict[str, np.ndarray]:
    """A key map file: ``{"KEY": {"action name": amount, ...}, ...}``."""
    raw = _read_json(path, "key map")
    names = list(task.action_names)
    if not isinstance(raw, dict):
        raise OperatorConfigError(f"key map {path}: expected an object of KEY: {{action: amount}}")
    keys = {}
    for key, command in raw.items():
        if key not in KEY_NAMES - CONTROL_KEYS:
            raise OperatorConfigError(f"key map {path}: {key!r} is not a motion key; "
                                      f"use {', '.join(sorted(KEY_NAMES - CONTROL_KEYS))}")
        unknown = sorted(set(command) - set(names)) if isinstance(command, dict) else ["(not an object)"]
        if unknown:
            raise OperatorConfigError(f"key map {path}: {key} names {unknown}, not actions of "
                                      f"{task.name} ({', '.join(names)})")
        vector = np.zeros(len(names), np.float32)
        for action, amount in command.items():
            vector[names.index(action)] = float(amount)
        keys[key] = vector
    return keys


def _read_json(path: str | Path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except OSError as err:
        raise OperatorConfigError(f"{what} {path}: {err.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise OperatorConfigError(f"{what} {path} is not valid JSON: {err}") from None


class InputSource(abc.ABC):
    """Where a person's key presses come from."""

    wait = False
    """Whether each episode waits for the person's Space."""

    def open(self, env, status: tuple[str, str]) -> None:
        """Called before the first episode with the env and the status to show (labels, values)."""

    @abc.abstractmethod
    def poll(self, episode: int, step: int, status: tuple[str, str]) -> list[str]:
        """Key names pressed since the previous control step of this episode."""

    def wait_for_start(self, status: tuple[str, str]) -> None:
        """Returns when the person is ready for the next episode (or has closed the window);
        at once unless ``wait``."""

    @property
    def closed(self) -> bool:
        """True once the person has closed the window."""
        return False

    def close(self) -> None:
        pass


class ScriptedEvents(InputSource):
    """Key presses read from a list of ``{"episode", "step", "key", "repeat"}`` events."""

    def __init__(self, events: str | Path | list):
        raw = _read_json(events, "events file") if isinstance(events, (str, Path)) else events
        if not isinstance(raw, list):
            raise OperatorConfigError("events: expected a JSON list of {episode, step, key} objects")
        self._presses: dict[tuple[int, int], list[str]] = {}
        for n, event in enumerate(raw):
            try:
                key, step = event["key"], int(event["step"])
                episode, repeat = int(event.get("episode", 0)), int(event.get("repeat", 1))
            except (TypeError, KeyError, ValueError):
                raise OperatorConfigError(f"events[{n}]: expected {{\"step\": int, \"key\": name}}, "
                                          f"got {event!r}") from None
            if key not in KEY_NAMES:
                raise OperatorConfigError(f"events[{n}]: unknown key {key!r}; keys: {', '.join(sorted(KEY_NAMES))}")
            for t in range(step, step + repeat):
                self._presses.setdefault((episode, t), []).append(key)

    def poll(self, episode: int, step: int, status: tuple[str, str]) -> list[str]:
        return self._presses.get((episode, step), [])


def screen_problem() -> str | None:
    """Why no window can be opened here, in GLFW's words (no display, no OpenGL), or None.

    MuJoCo's viewer opens its window in a thread of its own, and there a failure ends the
    process (exit 1) instead of raising; a hidden window made here first turns it into a
    message before anything is written. Not on macOS, where GLFW belongs to the mjpython
    launcher's main thread and must not be started from this one."""
    if sys.platform == "darwin":
        return None
    try:
        import glfw
    except ImportError as err:  # no GLFW library for this platform
        return str(err)
    messages: list[str] = []
    previous = glfw.set_error_callback(lambda code, text: messages.append(text.decode(errors="replace")))
    try:
        if not glfw.init():
            return "; ".join(messages) or "GLFW cannot start"
        try:
            glfw.window_hint(glfw.VISIBLE, glfw.FALSE)
            window = glfw.create_window(16, 16, "dipa", None, None)
            if not window:
                return "; ".join(messages) or "GLFW cannot create an OpenGL window"
            glfw.destroy_window(window)
        finally:
            glfw.terminate()
    finally:
        glfw.set_error_callback(previous)
    return None


class ViewerKeyboard(InputSource):
    """Presses from MuJoCo's passive viewer; ``poll`` shows the latest state and waits for
    the next control tick, so the person sees and acts in real time."""

    def __init__(self, rate_hz: float, *, wait: bool):
        problem = screen_problem()
        if problem:
            raise OperatorConfigError(f"human operator: MuJoCo's viewer cannot open a window here ({problem}); "
                                      f"without a screen give scripted presses: --operator-option events=FILE")
        self.period = 1.0 / rate_hz
        self.wait = wait
        self._presses: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._viewer = None
        self._window_threads: list[threading.Thread] = []
        self._next_tick = 0.0
        self._after_start: list[str] = []

    def on_key(self, keycode: int) -> None:
        """The viewer's ``key_callback`` (runs in the viewer's thread)."""
        if keycode in GLFW_KEYS:
            self._presses.put(GLFW_KEYS[keycode])

    def open(self, env, status: tuple[str, str]) -> None:
        import mujoco
        import mujoco.viewer

        before = set(threading.enumerate())
        try:
            self._viewer = mujoco.viewer.launch_passive(env.unwrapped.model, env.unwrapped.data,
                                                        key_callback=self.on_key)
        except RuntimeError as err:  # macOS outside the mjpython launcher
            raise OperatorConfigError(f"human operator: cannot open MuJoCo's viewer ({err})") from None
        # The window lives in a daemon thread that launch_passive starts; close() waits for it.
        self._window_threads = [t for t in threading.enumerate() if t not in before]
        self._status_grid = mujoco.mjtGridPos.mjGRID_TOPLEFT
        self._show(status)

    def _show(self, status: tuple[str, str]) -> None:
        self._viewer.set_texts((None, self._status_grid, *status))
        self._viewer.sync()

    def poll(self, episode: int, step: int, status: tuple[str, str]) -> list[str]:
        self._show(status)
        now = time.monotonic()
        if step == 0 or now > self._next_tick + self.period:  # a slow step does not make the next ones rush
            self._next_tick = now
        time.sleep(max(0.0, self._next_tick - now))
        self._next_tick += self.period
        presses, self._after_start = self._after_start + self._take_presses(), []
        return presses

    def wait_for_start(self, status: tuple[str, str]) -> None:
        """Shows ``status`` until Space is pressed; keys pressed before it are dropped, keys
        pressed after it count for the episode's first step.

        The episode's starting scene is kept as it is: MuJoCo's viewer answers Backspace (the
        discard key) with a reset of its own to the model's default pose, which it carries out
        at a later sync, after the env has set up the redo's scene."""
        import mujoco

        model, data = self._viewer.m, self._viewer.d
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        scene = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, scene, spec)
        while not self.closed:
            self._show(status)
            if self.wait:
                time.sleep(self.period)
            with self._viewer.lock():
                mujoco.mj_setState(model, data, scene, spec)
                mujoco.mj_forward(model, data)
            presses = self._take_presses()
            if not self.wait or START in presses:
                self._after_start = presses[presses.index(START) + 1:] if START in presses else presses
                return

    def _take_presses(self) -> list[str]:
        presses = []
        while not self._presses.empty():
            presses.append(self._presses.get())
        return presses

    @property
    def closed(self) -> bool:
        return self._viewer is not None and not self._viewer.is_running()

    def close(self) -> None:
        """Closes the window and waits until its thread has destroyed it: ``Handle.close`` only
        asks, and a window still drawing when the interpreter exits (GLFW's terminate runs at
        exit) crashes the process or aborts it with an X error."""
        if self._viewer is not None:
            self._viewer.close()
            for thread in self._window_threads:
                thread.join()
            self._viewer, self._window_threads = None, []


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):
        return "human"


class HumanOperator(Operator):
    """A person at the keyboard; see the module docstring.

    ``events``: a JSON file (or list) of scripted presses instead of the viewer;
    ``keys``: a key map file; ``step``: action units per press for the default key map;
    ``operator_id``: who demonstrates (default: the login name); ``rate_hz``: control steps
    per second in the viewer (default the task's fps); ``wait``: whether each episode in the
    viewer waits for Space (default true). ``attach``, which the collection calls before the
    first episode, opens the window.
    """

    kind = "human"
    commits_each_episode = True

    def __init__(self, task, *, events: str | Path | list | None = None, keys: str | Path | None = None,
                 step: float = 1.0, operator_id: str | None = None, rate_hz: float | None = None,
                 wait: bool = True):
        super().__init__(task, operator_id=operator_id or _login_name())
        self.key_map = load_key_map(keys, task) if keys is not None else default_key_map(task, float(step))
        rate = task.fps if rate_hz is None else rate_hz
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.1 <= rate <= task.fps:
            raise OperatorConfigError(f"human operator: rate_hz must be a number of steps per second from 0.1 "
                                      f"to the task's fps {task.fps}, got {rate!r}")
        if not isinstance(wait, bool):
            raise OperatorConfigError(f"human operator: wait must be true or false, got {wait!r}")
        self.rate_hz = float(rate)
        self.source = ScriptedEvents(events) if events is not None else ViewerKeyboard(self.rate_hz, wait=wait)
        self._low = self._high = None
        self._iteration, self._sigma_std = None, None
        self._episode = -1
        self._step = 0
        self._command = np.zeros(len(task.action_names), np.float32)
        self._end_episode = self._discard = False
        self._last_disturbance: np.ndarray | None = None

    def attach(self, env, *, iteration: int, sigma: np.ndarray) -> None:
        self._low, self._high = env.action_space.low, env.action_space.high
        sigma = np.asarray(sigma, np.float64)
        self._iteration = iteration
        self._sigma_std = np.sqrt(np.diag(sigma) if sigma.ndim == 2 else sigma)
        self.source.open(env, self._status(self.task.cycle[0]))

    def close(self) -> None:
        self.source.close()

    def reset(self, state: np.ndarray, *, rng: np.random.Generator) -> None:
        self._episode += 1
        self._step = 0
        self._end_episode = self._discard = False
        self._last_disturbance = None
        self.source.wait_for_start(self._status(self.task.cycle[0], state, waiting=self.source.wait))
        self._discard = self.source.closed  # closed while waiting: this episode never started

    def _status(self, mode: int, state: np.ndarray | None = None, *, waiting: bool = False) -> tuple[str, str]:
        """What the window shows: a column of labels and one of values."""
        m = self.task.modes[mode]
        if waiting:
            role = "waiting: press Space to start"
        else:
            role = "manual: you drive" if m.manual else "automatic: watch"
        sigma = "-" if self._sigma_std is None else ", ".join(f"{v:.3g}" for v in self._sigma_std)
        epsilon = "-" if self._last_disturbance is None else ", ".join(f"{v:+.3g}" for v in self._last_disturbance)
        rate = f"{self.rate_hz:g} steps/s" + (f" (task: {self.task.fps})" if self.rate_hz != self.task.fps else "")
        labels = ("mode\nrole\niteration\ndisturbance σ\nε, last manual step\nautomation\nstep rate\n"
                  "episode / step\nkeys")
        values = (f"{m.id} {m.name}\n{role}\n{self._iteration or '-'}\n{sigma}\n{epsilon}\n"
                  f"{self._automation(mode, state)}\n{rate}\n{self._episode} / {self._step}\n"
                  f"arrows, PgUp/PgDn, Ins/Del move; Enter: next mode; End: end episode; "
                  f"Backspace: discard and redo")
        return labels, values

    def _automation(self, mode: int, state: np.ndarray | None) -> str:
        """What the automation does now (an automatic mode) or after the next Enter."""
        if not self.task.modes[mode].manual:
            if state is None:
                return "drives"
            action = self.task.auto_action(mode, state)
            return "drives " + ", ".join(f"{name} {v:+.3g}" for name, v in zip(self.task.action_names, action))
        following = self.task.modes[self.task.next_mode(mode)]
        if following.id == mode:
            return "-"
        return f"after Enter: {following.name} ({'you drive' if following.manual else 'automatic'})"

    def executed(self, disturbance: np.ndarray) -> None:
        self._last_disturbance = np.array(disturbance)

    def next_mode(self, state: np.ndarray, mode: int) -> int:
        presses = [] if self.source.closed else self.source.poll(self._episode, self._step,
                                                                 self._status(mode, state))
        self._step += 1
        self._command = sum((self.key_map[k] for k in presses if k in self.key_map),
                            np.zeros(len(self.task.action_names), np.float32))
        if self._low is not None:
            self._command = np.clip(self._command, self._low, self._high)
        self._end_episode |= END in presses
        self._discard |= DISCARD in presses
        return self.task.next_mode(mode) if NEXT_MODE in presses else mode

    def act(self, state: np.ndarray, mode: int) -> np.ndarray:
        return self._command.astype(np.float32)

    def done(self) -> bool:
        return self._end_episode or self._discard or self.source.closed

    def discarded(self) -> bool:
        return self._discard

    def stopped(self) -> bool:
        return self.source.closed
