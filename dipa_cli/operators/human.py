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

Both go through the same key map. Its default keys are on every laptop keyboard (no Page Up,
Insert, End or keypad, which many reach only through Fn, if at all) and are none of the keys
MuJoCo's viewer acts on itself (letters, 0-5, Tab, [ ] ...; Backspace aside, whose reset the
redo undoes). The default motion keys suit tasks whose actions are position deltas (names
ending in x, y, z, theta): each press moves ``step`` action units along an axis, presses between
two control steps add up, and the sum is clipped to the action space.

| key (name in key maps and events) | command                      |
|-----------------------------------|------------------------------|
| Right / Left (RIGHT / LEFT)       | +x / −x                      |
| Up / Down (UP / DOWN)             | +y / −y                      |
| = / - (EQUAL / MINUS)             | +z / −z                      |
| 9 / 8                             | +theta / −theta (open/close) |
| Enter (ENTER)                     | next mode of the cycle       |
| Esc (ESCAPE)                      | end the episode (the next one waits for Space) |
| Backspace (BACKSPACE)             | throw this episode away and redo it (same scene; nothing of it is recorded) |
| Space (SPACE)                     | start the episode (while the window says "press Space") |

``keys=FILE`` (JSON, or TOML for a ``.toml`` name) changes the map key by key; each key it names
gets the command given, the others keep theirs::

    {"END": "end_episode", "PAGE_UP": {"delta.z": 1.0}, "PAGE_DOWN": {"delta.z": -1.0},
     "KP_9": {"delta.x": 0.5, "delta.y": 0.5}}

A command is a control (``next_mode``, ``end_episode``, ``discard``, ``start``) or the action
units one press adds per action name. Every control keeps at least one key. Keys are named as
GLFW names them (``GLFW_KEYS``); a letter, 0-5 or another key the viewer uses (``VIEWER_KEYS``)
still does its viewer thing as well.

Closing the window ends the episode and the collection (as Ctrl-C in the terminal does);
every finished episode is kept; closing it while waiting for Space records nothing more.
"""

from __future__ import annotations

import abc
import getpass
import math
import queue
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

from dipa_cli import limits
from dipa_cli.dataset import paths
from dipa_cli.errors import DipaError
from dipa_cli.operators.base import Operator
from dipa_cli.operators.registry import OperatorConfigError

NEXT_MODE, END_EPISODE, DISCARD, START = "next_mode", "end_episode", "discard", "start"
CONTROLS = {NEXT_MODE: "next mode of the cycle", END_EPISODE: "end the episode (the next one waits for Space)",
            DISCARD: "throw the episode away and redo it", START: "start the episode"}
DEFAULT_CONTROL_KEYS = {NEXT_MODE: "ENTER", END_EPISODE: "ESCAPE", DISCARD: "BACKSPACE", START: "SPACE"}
AXIS_KEYS = {"x": ("RIGHT", "LEFT"), "y": ("UP", "DOWN"), "z": ("EQUAL", "MINUS"), "theta": ("9", "8")}

# GLFW key codes, as MuJoCo's viewer passes them to ``key_callback``, by GLFW's names for them.
GLFW_KEYS = {
    32: "SPACE", 39: "APOSTROPHE", 44: "COMMA", 45: "MINUS", 46: "PERIOD", 47: "SLASH",
    **{code: chr(code) for code in range(48, 58)}, 59: "SEMICOLON", 61: "EQUAL",
    **{code: chr(code) for code in range(65, 91)}, 91: "LEFT_BRACKET", 92: "BACKSLASH", 93: "RIGHT_BRACKET",
    96: "GRAVE_ACCENT", 256: "ESCAPE", 257: "ENTER", 258: "TAB", 259: "BACKSPACE", 260: "INSERT", 261: "DELETE",
    262: "RIGHT", 263: "LEFT", 264: "DOWN", 265: "UP", 266: "PAGE_UP", 267: "PAGE_DOWN", 268: "HOME", 269: "END",
    **{290 + i: f"F{i + 1}" for i in range(12)}, **{320 + i: f"KP_{i}" for i in range(10)},
    330: "KP_DECIMAL", 331: "KP_DIVIDE", 332: "KP_MULTIPLY", 333: "KP_SUBTRACT", 334: "KP_ADD", 335: "KP_ENTER",
    336: "KP_EQUAL"}
KEY_NAMES = frozenset(GLFW_KEYS.values())
# Keys every laptop keyboard has as a key of its own. Not among them: Insert, Delete, Home, End,
# Page Up/Down (a MacBook and many small laptops reach them only as Fn + another key, if at all),
# the keypad, and F1-F12 (Fn + the media keys, or a touch bar).
LAPTOP_KEYS = frozenset(name for code, name in GLFW_KEYS.items() if code < 256) | {
    "ESCAPE", "ENTER", "TAB", "BACKSPACE", "RIGHT", "LEFT", "DOWN", "UP"}
# Keys MuJoCo's passive viewer acts on itself, whatever the key callback does: every letter and
# ` , ; ' / \ toggle a rendering option, 0-5 a geom group, [ ] switch to a fixed camera, Tab hides
# its panel, Page Up selects a parent body, F1-F7 open panels, Backspace resets its scene (the
# redo of a discarded episode undoes that; see ViewerKeyboard.wait_for_start).
VIEWER_KEYS = frozenset({chr(c) for c in range(65, 91)} | set("012345") | {
    "GRAVE_ACCENT", "COMMA", "SEMICOLON", "APOSTROPHE", "SLASH", "BACKSLASH", "LEFT_BRACKET", "RIGHT_BRACKET",
    "TAB", "PAGE_UP", "BACKSPACE"} | {f"F{i}" for i in range(1, 8)})
SHOWN = {"RIGHT": "Right", "LEFT": "Left", "UP": "Up", "DOWN": "Down", "EQUAL": "=", "MINUS": "-",
         "ESCAPE": "Esc", "ENTER": "Enter", "BACKSPACE": "Backspace", "SPACE": "Space"}


def shown(key: str) -> str:
    """How the overlay and the help name ``key``."""
    return SHOWN.get(key, key)


def keys_of(key_map: dict[str, np.ndarray | str], control: str) -> list[str]:
    """The keys that give ``control``."""
    return [key for key, command in key_map.items() if isinstance(command, str) and command == control]


# What ``dipa operators`` shows of the default keys (the module docstring has the same table).
def _help_keys(*keys: str) -> str:
    text = " / ".join(map(shown, keys))
    names = " / ".join(keys)
    return text if text == names else f"{text} ({names})"


KEY_HELP = tuple([(_help_keys(plus, minus), f"move ±{axis}" + (" (open/close)" if axis == "theta" else ""))
                  for axis, (plus, minus) in AXIS_KEYS.items()]
                 + [(_help_keys(DEFAULT_CONTROL_KEYS[control]), f"{text} [{control}]")
                    for control, text in CONTROLS.items()])


def _axis(action_name: str) -> str | None:
    name = action_name.lower()
    for prefix in ("delta.", "delta_", "d"):
        if name.startswith(prefix) and name[len(prefix):] in AXIS_KEYS:
            return name[len(prefix):]
    return None


def default_motion_keys(task, step: float) -> dict[str, np.ndarray] | None:
    """Key name → action vector of one press, for position-delta actions; None when an action
    has no default key."""
    keys = {}
    for i, name in enumerate(task.action_names):
        axis = _axis(name)
        if axis is None:
            return None
        plus, minus = AXIS_KEYS[axis]
        for key, sign in ((plus, 1.0), (minus, -1.0)):
            keys.setdefault(key, np.zeros(len(task.action_names), np.float32))[i] = sign * step
    return keys


def default_key_map(task, step: float) -> dict[str, np.ndarray | str]:
    """Key name → its command: an action vector of one press, or a control's name."""
    motion = default_motion_keys(task, step)
    if motion is None:
        unnamed = next(name for name in task.action_names if _axis(name) is None)
        raise OperatorConfigError(f"human operator: no default key for action {unnamed!r} of task "
                                  f"{task.name}; give a key map with keys=FILE")
    return {**motion, **{key: control for control, key in DEFAULT_CONTROL_KEYS.items()}}


def load_key_map(path: str | Path, task, step: float) -> dict[str, np.ndarray | str]:
    """The default map changed by the key map file ``path`` (module docstring); every problem
    is one line naming the file."""
    path = Path(path)
    data = paths.read_file(path, limits.MAX_KEY_MAP_BYTES)
    if path.suffix.lower() == ".toml":
        try:
            raw = tomllib.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise OperatorConfigError(f"key map {path} is not valid TOML: {err}") from None
    else:
        raw = paths.loads_json(data, path)
    if not isinstance(raw, dict):
        raise OperatorConfigError(f"key map {path}: expected an object of KEY: command")
    names = list(task.action_names)
    keys = dict(default_motion_keys(task, step) or {})
    keys.update({key: control for control, key in DEFAULT_CONTROL_KEYS.items()})
    for key, command in raw.items():
        if key not in KEY_NAMES:
            raise OperatorConfigError(f"key map {path}: unknown key {key!r}; keys: {', '.join(sorted(KEY_NAMES))}")
        if isinstance(command, str):
            if command not in CONTROLS:
                raise OperatorConfigError(f"key map {path}: {key} names {command!r}, not a control "
                                          f"({', '.join(CONTROLS)}) or an object of action amounts")
            keys[key] = command
            continue
        if not isinstance(command, dict) or not command:
            raise OperatorConfigError(f"key map {path}: {key} must name a control ({', '.join(CONTROLS)}) or "
                                      f"give action amounts, e.g. {{{names[0]!r}: 1.0}}; got {command!r}")
        unknown = sorted(set(command) - set(names))
        if unknown:
            raise OperatorConfigError(f"key map {path}: {key} names {', '.join(map(repr, unknown))}, not actions of "
                                      f"{task.name} ({', '.join(names)})")
        vector = np.zeros(len(names), np.float32)
        for action, amount in command.items():
            if isinstance(amount, bool) or not isinstance(amount, (int, float)) or not math.isfinite(amount):
                raise OperatorConfigError(f"key map {path}: {key} moves {action} by {amount!r}, not a finite number")
            vector[names.index(action)] = amount
        keys[key] = vector
    unbound = [control for control in CONTROLS if not keys_of(keys, control)]
    if unbound:
        raise OperatorConfigError(f"key map {path} leaves {', '.join(unbound)} without a key; bind "
                                  f"{'it' if len(unbound) == 1 else 'them'} to another key")
    if not any(not isinstance(command, str) for command in keys.values()):
        raise OperatorConfigError(f"key map {path}: no key moves; task {task.name} has no default motion keys, "
                                  f"give action amounts for its actions ({', '.join(names)})")
    return keys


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


def _event_number(event: dict, field: str, default: int | None, low: int, high: int) -> int:
    value = event.get(field, default)
    if type(value) is not int:
        raise ValueError
    limits.check_range(field, value, low, high)
    return value


class ScriptedEvents(InputSource):
    """Key presses read from a list of ``{"episode", "step", "key", "repeat"}`` events."""

    def __init__(self, events: str | Path | list):
        if isinstance(events, (str, Path)):
            raw = paths.loads_json(paths.read_file(Path(events), limits.MAX_EVENTS_BYTES), Path(events))
        else:
            raw = events
        if not isinstance(raw, list):
            raise OperatorConfigError("events: expected a JSON list of {episode, step, key} objects")
        self._presses: dict[tuple[int, int], list[str]] = {}
        total = 0
        for n, event in enumerate(raw):
            try:
                key = event["key"]
                step = _event_number(event, "step", None, 0, limits.MAX_EPISODE_FRAMES)
                episode = _event_number(event, "episode", 0, 0, limits.MAX_EPISODES)
                repeat = _event_number(event, "repeat", 1, 0, limits.MAX_EPISODE_FRAMES)
            except (TypeError, KeyError, ValueError, AttributeError):
                raise OperatorConfigError(f"events[{n}]: expected {{\"step\": int, \"key\": name}}, "
                                          f"got {event!r}"[:300]) from None
            except DipaError as err:
                raise OperatorConfigError(f"events[{n}]: {err}") from None
            if not isinstance(key, str) or key not in KEY_NAMES:
                raise OperatorConfigError(f"events[{n}]: unknown key {key!r}; keys: {', '.join(sorted(KEY_NAMES))}")
            total += repeat
            if total > limits.MAX_SCRIPTED_PRESSES:
                raise OperatorConfigError(f"events: more than {limits.MAX_SCRIPTED_PRESSES} presses in all")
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

    def __init__(self, rate_hz: float, *, wait: bool, start_keys: frozenset[str]):
        problem = screen_problem()
        if problem:
            raise OperatorConfigError(f"human operator: MuJoCo's viewer cannot open a window here ({problem}); "
                                      f"without a screen give scripted presses: --operator-option events=FILE")
        self.period = 1.0 / rate_hz
        self.wait = wait
        self.start_keys = start_keys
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
            # without MuJoCo's side panels (Tab and Shift+Tab bring them back), which would cover
            # most of the window and the task's areas
            self._viewer = mujoco.viewer.launch_passive(env.unwrapped.model, env.unwrapped.data,
                                                        key_callback=self.on_key, show_left_ui=False,
                                                        show_right_ui=False)
        except RuntimeError as err:  # macOS outside the mjpython launcher
            raise OperatorConfigError(f"human operator: cannot open MuJoCo's viewer ({err})") from None
        with self._viewer.lock():  # the scene lower in the window, below the status lines
            self._viewer.cam.lookat[2] += 0.2 * self._viewer.m.stat.extent
        # The window lives in a daemon thread that launch_passive starts; close() waits for it.
        self._window_threads = [t for t in threading.enumerate() if t not in before]
        self._status_grid = mujoco.mjtGridPos.mjGRID_TOPLEFT
        self._show(status)

    def _show(self, status: tuple[str, str]) -> None:
        self._viewer.set_texts((None, self._status_grid, *(overlay_text(text) for text in status)))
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
        """Shows ``status`` until a start key (Space) is pressed; keys pressed before it are
        dropped, keys pressed after it count for the episode's first step.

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
            started = [i for i, key in enumerate(presses) if key in self.start_keys]
            if not self.wait or started:
                self._after_start = presses[started[0] + 1:] if started else presses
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


OVERLAY_ASCII = {"σ": "sigma", "ε": "eps", "Σ": "Sigma", "→": "->", "±": "+/-", "²": "^2", "×": "x", "−": "-"}
"""MuJoCo's overlay font has ASCII glyphs only: what it shows for the others."""


def overlay_text(text: str) -> str:
    """``text`` as MuJoCo's overlay can draw it (``OVERLAY_ASCII``, else ``?``)."""
    return "".join(OVERLAY_ASCII.get(c, c if c.isascii() else "?") for c in text)


def describe_keys(key_map: dict[str, np.ndarray | str]) -> tuple[str, str]:
    """The overlay's lines of keys: which move, and each control's keys (two lines, so that
    neither runs past the window's edge)."""
    moving = " ".join(shown(key) for key, command in key_map.items() if not isinstance(command, str))
    controls = "; ".join(f"{'/'.join(map(shown, keys_of(key_map, control)))}: {control.replace('_', ' ')}"
                         for control in CONTROLS)
    return f"{moving} move", controls


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (OSError, KeyError):
        return "human"


class HumanOperator(Operator):
    """A person at the keyboard; see the module docstring.

    ``events``: a JSON file (or list) of scripted presses instead of the viewer;
    ``keys``: a key map file (JSON or TOML) that changes the default keys; ``step``: action
    units per press of the default motion keys;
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
        if isinstance(step, bool) or not isinstance(step, (int, float)) or not 0 < step < float("inf"):
            raise OperatorConfigError(f"human operator: step must be a positive number of action units, got {step!r}")
        step = float(step)
        self.key_map = load_key_map(keys, task, step) if keys is not None else default_key_map(task, step)
        rate = task.fps if rate_hz is None else rate_hz
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.1 <= rate <= task.fps:
            raise OperatorConfigError(f"human operator: rate_hz must be a number of steps per second from 0.1 "
                                      f"to the task's fps {task.fps}, got {rate!r}")
        if not isinstance(wait, bool):
            raise OperatorConfigError(f"human operator: wait must be true or false, got {wait!r}")
        self.rate_hz = float(rate)
        self.source = (ScriptedEvents(events) if events is not None
                       else ViewerKeyboard(self.rate_hz, wait=wait, start_keys=frozenset(keys_of(self.key_map, START))))
        self._low = self._high = None
        self._iteration, self._sigma_std = None, None
        self._episode = -1
        self._step = 0
        self._command = np.zeros(len(task.action_names), np.float32)
        self._end_episode = self._discard = False
        self._last_disturbance: np.ndarray | None = None
        self._keys_lines = describe_keys(self.key_map)
        self._last_episode = "-"

    def attach(self, env, *, iteration: int, sigma: np.ndarray) -> None:
        self._low, self._high = env.action_space.low, env.action_space.high
        sigma = np.asarray(sigma, np.float64)
        self._iteration = iteration
        self._sigma_std = np.sqrt(np.diag(sigma) if sigma.ndim == 2 else sigma)
        self.source.open(env, self._status(self.task.cycle[0]))

    def close(self) -> None:
        self.source.close()

    def reset(self, state: np.ndarray, *, rng: np.random.Generator) -> None:
        if self._episode >= 0:
            self._last_episode = (f"{self._episode} discarded: nothing of it recorded, its scene again"
                                  if self._discard else f"{self._episode} ended and recorded")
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
                  "episode / step\nlast episode\nkeys\ncontrols")
        values = (f"{m.id} {m.name}\n{role}\n{self._iteration or '-'}\n{sigma}\n{epsilon}\n"
                  f"{self._automation(mode, state)}\n{rate}\n{self._episode} / {self._step}\n{self._last_episode}\n"
                  + "\n".join(self._keys_lines))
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
        commands = [self.key_map[k] for k in presses if k in self.key_map]
        controls = {c for c in commands if isinstance(c, str)}
        self._command = sum((c for c in commands if not isinstance(c, str)),
                            np.zeros(len(self.task.action_names), np.float32))
        if self._low is not None:
            self._command = np.clip(self._command, self._low, self._high)
        self._end_episode |= END_EPISODE in controls
        self._discard |= DISCARD in controls
        return self.task.next_mode(mode) if NEXT_MODE in controls else mode

    def act(self, state: np.ndarray, mode: int) -> np.ndarray:
        return self._command.astype(np.float32)

    def done(self) -> bool:
        return self._end_episode or self._discard or self.source.closed

    def discarded(self) -> bool:
        return self._discard

    def stopped(self) -> bool:
        return self.source.closed
