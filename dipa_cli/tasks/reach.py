"""Reach and press: a small two-mode task (paper Fig. 1 style) for fast end-to-end runs.

A fingertip on X/Y/Z slide joints must press a round button placed at random on the table.
With partial automation mode 0 "reach" is manual (bring the fingertip over the button) and
mode 1 "press" is automatic (straight down, ΔZ = −2 cm per step); cycle 0→1→0, the operator
returning to 0 after a press that missed. Episodes take about ten steps.

Units as in pick-and-place: 1 position unit = 1 cm = 0.01 m of the MuJoCo scene; 10 Hz.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from dipa_cli.tasks.base import ConstantAutomation, Mode, Task, TaskConfigError
from dipa_cli.tasks.rendering import OverviewRendering

UNIT_M = 0.01
BUTTON_RADIUS = 2.5
BUTTON_TOP = 1.0
BUTTON_AREA = (8.0, 16.0, -6.0, 6.0)
"""(x_min, x_max, y_min, y_max) the button's centre is drawn from, uniformly."""
PRESS_TOLERANCE = 0.1
"""The fingertip presses the button when its bottom is at most this far above the top."""
FINGER_START = (0.0, 0.0, 5.0)
FINGER_LIMITS = ((-10.0, 25.0), (-15.0, 15.0), (0.5, 15.0))
FINGER_RADIUS = 1.0
ACTION_LIMIT = np.array([6.0, 6.0, 6.0], np.float32)
PRESS = np.array([0.0, 0.0, -2.0], np.float32)

TIMESTEP = 0.005
SUBSTEPS = 20


def pressing(x, y, z, button_x, button_y):
    """Whether the fingertip at (x, y, z) presses the button; floats or arrays of the state's
    columns (``pressing(*state.T)``)."""
    over = (x - button_x) ** 2 + (y - button_y) ** 2 < BUTTON_RADIUS**2
    return over & (z <= BUTTON_TOP + PRESS_TOLERANCE)


class ReachTask(ConstantAutomation, Task):
    """Press a randomly placed button; see the module docstring. State: fingertip X, Y, Z (Z of
    its lowest point) and the button's X, Y, all in cm. Action: ΔX, ΔY, ΔZ in cm."""

    name = "reach"
    judge = "scripted"
    cameras = ("overview",)

    def __init__(self, partial_automation: bool = True, max_steps: int | None = None):
        if not isinstance(partial_automation, bool):
            raise TaskConfigError(f"partial_automation must be true or false, got {partial_automation!r}")
        self.env_id = "dipa/Reach-v0"
        if max_steps is None:
            max_steps = gymnasium.spec(self.env_id).max_episode_steps
        elif type(max_steps) is not int or max_steps < 1:
            raise TaskConfigError(f"max_steps must be a positive integer, got {max_steps!r}")
        self._partial_automation = partial_automation
        self._max_steps = max_steps
        if partial_automation:
            self._modes = (Mode(0, "reach", True), Mode(1, "press", False))
            self._cycle = (0, 1)
        else:
            self._modes = (Mode(0, "manual", True),)
            self._cycle = (0,)
        self._auto_table = np.zeros((len(self._modes), len(ACTION_LIMIT)), np.float32)
        if partial_automation:
            self._auto_table[1] = PRESS

    @property
    def config(self) -> dict[str, Any]:
        return {"partial_automation": self._partial_automation, "max_steps": self._max_steps}

    @property
    def modes(self) -> tuple[Mode, ...]:
        return self._modes

    @property
    def cycle(self) -> tuple[int, ...]:
        return self._cycle

    @property
    def state_names(self) -> tuple[str, ...]:
        return ("finger.x", "finger.y", "finger.z", "button.x", "button.y")

    @property
    def environment_state_names(self) -> tuple[str, ...]:
        return ("button.x", "button.y")

    @property
    def action_names(self) -> tuple[str, ...]:
        return ("delta.x", "delta.y", "delta.z")

    @property
    def action_units(self) -> tuple[str, ...]:
        return ("cm", "cm", "cm")

    @property
    def action_policy_inputs(self) -> tuple[str, ...]:
        return self.state_names

    @property
    def fps(self) -> int:
        return round(1 / (TIMESTEP * SUBSTEPS))

    @property
    def max_steps(self) -> int:
        return self._max_steps

    def make_env(self, render_mode: str | None = None):
        return gymnasium.make(self.env_id, render_mode=render_mode, max_episode_steps=self._max_steps)


def _scene_xml() -> str:
    u = UNIT_M
    mass, omega = 0.1, 100.0
    (x0, x1), (y0, y1), (z0, z1) = ((lo * u, hi * u) for lo, hi in FINGER_LIMITS)
    servo = f'kp="{mass * omega**2}" kv="{2 * mass * omega}"'
    return f"""
<mujoco model="dipa_reach">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" gravity="0 0 0"/>
  <visual><quality shadowsize="0" offsamples="0"/></visual>
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="0.05 -0.35 0.3" xyaxes="1 0 0 0 0.65 0.76"/>
    <geom name="table" type="plane" size="0.3 0.2 0.01" rgba="0.55 0.55 0.5 1"/>
    <body name="button" mocap="true">
      <geom name="button" type="cylinder" size="{BUTTON_RADIUS * u} {BUTTON_TOP * u / 2}"
            pos="0 0 {BUTTON_TOP * u / 2}" rgba="0.85 0.15 0.1 1"/>
    </body>
    <body name="finger">
      <joint name="x" type="slide" axis="1 0 0" range="{x0} {x1}"/>
      <joint name="y" type="slide" axis="0 1 0" range="{y0} {y1}"/>
      <joint name="z" type="slide" axis="0 0 1" range="{z0} {z1}"/>
      <geom name="fingertip" type="sphere" size="{FINGER_RADIUS * u}" pos="0 0 {FINGER_RADIUS * u}"
            mass="{mass}" rgba="0.2 0.3 0.8 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="x" joint="x" {servo} ctrlrange="{x0} {x1}"/>
    <position name="y" joint="y" {servo} ctrlrange="{y0} {y1}"/>
    <position name="z" joint="z" {servo} ctrlrange="{z0} {z1}"/>
  </actuator>
</mujoco>"""


class ReachEnv(OverviewRendering, gymnasium.Env):
    """## Description
    A fingertip (a 1 cm sphere, position-controlled on X/Y/Z slide joints, no gravity) must
    press a red button of radius 2.5 cm whose top is 1 cm above the table. The button is fixed
    during an episode and collides with the fingertip, which therefore stops on it. One step is
    0.1 s. Units: 1 position unit = 1 cm.

    ## Action Space
    ``Box(-6, 6, (3,), float32)``: `delta.x`, `delta.y`, `delta.z` in cm; the new targets are
    the fingertip's position now plus Δ, clipped to x ∈ [−10, 25], y ∈ [−15, 15], z ∈ [0.5, 15].

    ## Observation Space
    ``Box(low, high, (5,), float32)``:

    | Num | Observation | Unit | Range     |
    |-----|-------------|------|-----------|
    | 0   | `finger.x`  | cm   | [−10, 25] |
    | 1   | `finger.y`  | cm   | [−15, 15] |
    | 2   | `finger.z`: height of the fingertip's lowest point | cm | [0.5, 15] |
    | 3   | `button.x`  | cm   | [8, 16]   |
    | 4   | `button.y`  | cm   | [−6, 6]   |

    ## Starting State
    Fingertip at (0, 0, 5) cm; button centre uniform in x ∈ [8, 16], y ∈ [−6, 6] cm, drawn
    from ``self.np_random``.

    ## Episode End
    Terminated (reward 1) when the fingertip presses the button: within 2.5 cm of its centre
    in X, Y and at most 1 mm above its top. Truncated by the registered limit, 40 steps.

    ## Arguments
    ``gymnasium.make("dipa/Reach-v0", render_mode=None)``; ``"rgb_array"`` renders the
    ``overview`` camera.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, width: int = 320, height: int = 240):
        import mujoco

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self._mujoco = mujoco
        self.render_mode = render_mode
        self._render_size = (height, width)
        self._renderer = None
        self.model = mujoco.MjModel.from_xml_string(_scene_xml())
        self.data = mujoco.MjData(self.model)
        self._finger_qpos = self.data.qpos[0:3]
        self._ctrl = self.data.ctrl
        self._button_pos = self.data.mocap_pos[0]
        self._low, self._high = self.model.actuator_ctrlrange.T.copy()

        self.action_space = gymnasium.spaces.Box(-ACTION_LIMIT, ACTION_LIMIT, dtype=np.float32)
        (fx, fy, fz), (bx0, bx1, by0, by1) = FINGER_LIMITS, BUTTON_AREA
        low = np.array([fx[0] - 1, fy[0] - 1, 0.0, bx0, by0], np.float32)
        high = np.array([fx[1] + 1, fy[1] + 1, fz[1] + 1, bx1, by1], np.float32)
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)

    def _observation(self) -> np.ndarray:
        obs = np.empty(5, np.float32)
        obs[0:3] = self._finger_qpos
        obs[3:5] = self._button_pos[:2]
        obs /= UNIT_M
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._mujoco.mj_resetData(self.model, self.data)
        self._finger_qpos[:] = np.array(FINGER_START) * UNIT_M
        self._ctrl[:] = self._finger_qpos
        x0, x1, y0, y1 = BUTTON_AREA
        self._button_pos[:] = (self.np_random.uniform(x0, x1) * UNIT_M,
                               self.np_random.uniform(y0, y1) * UNIT_M, 0.0)
        self._mujoco.mj_forward(self.model, self.data)
        return self._observation(), {"is_success": False}

    def step(self, action):
        a = np.minimum(np.maximum(action, -ACTION_LIMIT), ACTION_LIMIT)
        np.minimum(np.maximum(self._finger_qpos + a * UNIT_M, self._low), self._high, out=self._ctrl)
        self._mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        obs = self._observation()
        success = bool(pressing(*obs.tolist()))
        return obs, float(success), success, False, {"is_success": success}
