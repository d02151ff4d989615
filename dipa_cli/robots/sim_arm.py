"""``dipa_sim_arm``: a simulated gantry arm behind LeRobot's ``Robot`` API, for the real-robot
path without hardware (``dipa collect --task-file``, ``lerobot-teleoperate``, ``lerobot-record``,
``lerobot-rollout``).

MuJoCo simulates a tool on three slide joints (x, y, z) over a table with a button, each joint
driven by a position servo. ``send_action`` sets the targets — ``x.pos``, ``y.pos``, ``z.pos``
in cm, or ``delta_x``, ``delta_y``, ``delta_z`` (LeRobot's keyboard end-effector teleoperator's
keys, ``ee_step`` cm each) — clipped into the workspace, and simulates ``step_s`` seconds;
``get_observation`` reads where the joints are (and the overview camera with ``camera``).
Calibration is a no-op: a simulation has nothing to calibrate. mujoco is imported at ``connect``.
"""

from __future__ import annotations

import numpy as np
from lerobot.robots import Robot

from dipa_cli.robots.config_sim_arm import SimArmConfig

AXES = ("x", "y", "z")
POSITIONS = tuple(f"{a}.pos" for a in AXES)
DELTAS = tuple(f"delta_{a}" for a in AXES)
LOW = np.array([-10.0, -10.0, 0.0])
HIGH = np.array([10.0, 10.0, 10.0])
"""The workspace (cm): the joints' ranges."""
TIMESTEP = 0.002

SCENE = """
<mujoco model="dipa_sim_arm">
  <option timestep="{timestep}"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 1"/>
    <geom name="table" type="plane" size="0.2 0.2 0.01" rgba="0.8 0.8 0.8 1"/>
    <geom name="button" type="cylinder" pos="{bx} {by} 0.002" size="0.01 0.002" rgba="0.9 0.1 0.1 1"
          contype="0" conaffinity="0"/>
    <camera name="overview" pos="0 -0.25 0.25" xyaxes="1 0 0 0 0.7 0.7"/>
    <body name="carriage_x" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="-0.1 0.1" damping="90"/>
      <geom type="box" size="0.005 0.12 0.005" pos="0 0 0.15" mass="1" contype="0" conaffinity="0"/>
      <body name="carriage_y" gravcomp="1">
        <joint name="y" type="slide" axis="0 1 0" range="-0.1 0.1" damping="90"/>
        <geom type="box" size="0.01 0.01 0.01" pos="0 0 0.15" mass="1" contype="0" conaffinity="0"/>
        <body name="tool" gravcomp="1">
          <joint name="z" type="slide" axis="0 0 1" range="0 0.1" damping="90"/>
          <geom type="capsule" fromto="0 0 0.005 0 0 0.15" size="0.004" mass="1" rgba="0.2 0.3 0.9 1"
                contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position joint="x" kp="2000" ctrlrange="-0.1 0.1"/>
    <position joint="y" kp="2000" ctrlrange="-0.1 0.1"/>
    <position joint="z" kp="2000" ctrlrange="0 0.1"/>
  </actuator>
</mujoco>
"""


class SimArm(Robot):
    """The simulated arm; see the module docstring."""

    config_class = SimArmConfig
    name = "dipa_sim_arm"

    def __init__(self, config: SimArmConfig):
        super().__init__(config)
        self.config = config
        self.cameras: dict = {}  # LeRobot's camera devices (lerobot-record counts them); the view is rendered
        self._model = self._data = self._renderer = None

    @property
    def observation_features(self) -> dict:
        features: dict = dict.fromkeys(POSITIONS, float)
        if self.config.camera:
            features["overview"] = (self.config.camera_height, self.config.camera_width, 3)
        return features

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(POSITIONS if self.config.action_space == "position" else DELTAS, float)

    @property
    def is_connected(self) -> bool:
        return self._data is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        import mujoco

        bx, by = (v / 100 for v in self.config.button)
        self._model = mujoco.MjModel.from_xml_string(SCENE.format(timestep=TIMESTEP, bx=bx, by=by))
        self._data = mujoco.MjData(self._model)
        home = np.clip(np.asarray(self.config.home, np.float64), LOW, HIGH) / 100
        self._data.qpos[:] = home
        self._data.ctrl[:] = home
        mujoco.mj_forward(self._model, self._data)
        self._mujoco = mujoco

    def _check(self) -> None:
        if not self.is_connected:
            from lerobot.utils.errors import DeviceNotConnectedError

            raise DeviceNotConnectedError(f"{self} is not connected")

    def get_observation(self) -> dict:
        self._check()
        observation: dict = {name: float(q * 100) for name, q in zip(POSITIONS, self._data.qpos)}
        if self.config.camera:
            if self._renderer is None:
                self._renderer = self._mujoco.Renderer(self._model, self.config.camera_height, self.config.camera_width)
            self._renderer.update_scene(self._data, camera="overview")
            observation["overview"] = self._renderer.render()
        return observation

    def send_action(self, action: dict) -> dict:
        """Targets by position (cm) or by change (``delta_*``, ``ee_step`` cm each); an axis the
        action leaves out keeps its target. Returns the targets set, in ``action_features``' names."""
        self._check()
        target = self._data.ctrl * 100
        for i, (position, delta) in enumerate(zip(POSITIONS, DELTAS)):
            if position in action:
                target[i] = float(action[position])
            elif delta in action:
                target[i] += self.config.ee_step * float(action[delta])
        if not np.all(np.isfinite(target)):
            raise ValueError(f"{self}: a target that is not a finite number: {action}")
        target = np.clip(target, LOW, HIGH)
        self._data.ctrl[:] = target / 100
        for _ in range(max(1, round(self.config.step_s / TIMESTEP))):
            self._mujoco.mj_step(self._model, self._data)
        if self.config.action_space == "position":
            return dict(zip(POSITIONS, map(float, target)))
        return {delta: float(action.get(delta, 0.0)) for delta in DELTAS}

    def disconnect(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._model = self._data = self._renderer = None
