"""What the two soil tasks share: a bucket on X/Y/Z slides and a pitch hinge over a heightfield
soil (``soil.SoilModel``), the task description's common part and the Gymnasium env.

Units: metres, seconds, radians. The action is the bucket's velocity (Ẋ, Ẏ, Ż, θ̇) in m/s and
rad/s, as in the paper; each joint is a position servo whose target moves by the commanded
velocity times the elapsed time (MuJoCo ``intvelocity`` actuators), so a control step of
0.1 s moves a target by a tenth of the velocity: the automatic actions are the paper's figures
as they are. The joints' velocities are in the state.

The soil is not simulated by MuJoCo: the bucket collides with nothing and may pass through
the surface; the soil model works out from the bucket's pose at the end of each control step
what it cuts, holds and dumps, and the heightfield (``model.hfield_data``) is rewritten from
the model's heights so that renders show it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium
import numpy as np

from dipa_cli.tasks.base import ConstantAutomation, Mode, Task, TaskConfigError
from dipa_cli.tasks.rendering import OverviewRendering
from dipa_cli.tasks.soil import Bucket, SoilGrid, SoilModel, block_means

TIMESTEP = 0.01
SUBSTEPS = 10
CONTROL_PERIOD = TIMESTEP * SUBSTEPS
DENSITY = 0.65
DENSITY_NOISE = 0.05
"""Each episode's soil density is DENSITY + U(−DENSITY_NOISE, DENSITY_NOISE) (paper: 65 % ± 5 %)."""
MAX_EXCAVATIONS = 1000
"""Upper bound of the excavation count in the observation space."""
SERVO_OMEGA = 60.0
"""Natural frequency of the critically damped joint servos (rad/s): a commanded velocity is
reached within about 0.1 s, and a joint then follows 2v/ω behind its target."""

BUCKET_STATE = ("bucket.x", "bucket.y", "bucket.z", "bucket.theta",
                "bucket.vx", "bucket.vy", "bucket.vz", "bucket.vtheta", "bucket.load")
"""The machine's own state (``observation.state``); every later dimension describes the soil."""
COMMON_STATE = (*BUCKET_STATE, "pile.x", "pile.y", "pile.height", "excavations", "ahead.height")
"""The state's first dimensions in both tasks; ``bucket.load`` is a fraction of the capacity,
``ahead.height`` the highest surface in the strip a stroke cuts next (``SoilModel.ahead``)."""
ACTION_NAMES = ("velocity.x", "velocity.y", "velocity.z", "velocity.theta")
ACTION_UNITS = ("m/s", "m/s", "m/s", "rad/s")


@dataclass(frozen=True)
class SoilSite:
    """One soil scene: the grid, its rigid base and initial soil, the bucket and its reach."""

    name: str
    grid: SoilGrid
    bucket: Bucket
    repose_angle: float
    """Angle of repose of the soil (rad)."""
    base: np.ndarray
    """(ny, nx) rigid floor (m)."""
    pile_centre: tuple[float, float]
    pile_height: float
    pile_radius: float
    """The initial soil is a cone (``cone``) of this centre, height and radius (m) ..."""
    soil_area: np.ndarray
    """... on the cells of this (ny, nx) bool mask (none in a hole)."""
    pile_region: np.ndarray
    """(ny, nx) bool: where the pile's highest point is looked for."""
    limits: tuple[tuple[float, float], ...]
    """(low, high) of X, Y, Z (m) and θ (rad); the bucket's footprint stays on the grid."""
    start: tuple[float, float, float, float]
    action_limit: tuple[float, float, float, float]
    markers: str = ""
    """Extra visual MJCF in the world body (areas drawn on the ground)."""
    pile_shift: float = 0.0
    """Each episode moves the pile's centre by U(−pile_shift, pile_shift) in X and in Y (m)."""

    def initial_soil(self, centre: tuple[float, float] | None = None) -> np.ndarray:
        """(ny, nx) soil depth above the base at the start of an episode (m), the pile centred at
        ``centre`` (default: ``pile_centre``)."""
        cells = cone(self.grid, centre or self.pile_centre, self.pile_height, self.pile_radius)
        return np.where(self.soil_area, cells, 0.0)


class SoilTask(ConstantAutomation, Task):
    """The common part of the soil tasks; subclasses set the class attributes.

    The common state (``COMMON_STATE``) holds what the scripted operator's decisions read, so
    that they are functions of what the learned policies see: the bucket's pose, velocities and
    load, the pile's highest point, and ``ahead.height`` — the surface of the soil in front of
    the bucket (the strip a stroke along −X cuts next), which the depth image shows and which
    sets how deep the operator's edge cuts and when its stroke ends.

    Options: ``partial_automation`` (the paper's modes, or one manual mode for DART and BC),
    ``max_steps`` (default: the registered limit) and ``height_map`` (k: append the k × k
    block means of the surface height to the state, 0: none).
    """

    cameras = ("overview", "top", "height")
    env_id: ClassVar[str]
    pa_modes: ClassVar[tuple[Mode, ...]]
    automatic: ClassVar[dict[int, tuple[float, float, float, float]]]
    """Mode → its automatic velocity command."""
    task_state: ClassVar[tuple[str, ...]] = ()
    """State dimensions after ``COMMON_STATE`` and before the height map."""
    grid_shape: ClassVar[tuple[int, int]]
    """(ny, nx) of the site's grid, which bounds ``height_map``."""

    def __init__(self, partial_automation: bool = True, max_steps: int | None = None, height_map: int = 0):
        if not isinstance(partial_automation, bool):
            raise TaskConfigError(f"partial_automation must be true or false, got {partial_automation!r}")
        if max_steps is None:
            max_steps = gymnasium.spec(self.env_id).max_episode_steps
        elif isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise TaskConfigError(f"max_steps must be a positive integer, got {max_steps!r}")
        if (isinstance(height_map, bool) or not isinstance(height_map, int)
                or not 0 <= height_map <= min(self.grid_shape)):
            raise TaskConfigError(f"height_map must be an integer from 0 to {min(self.grid_shape)}, "
                                  f"got {height_map!r}")
        self._partial_automation = partial_automation
        self._max_steps = max_steps
        self.height_map = height_map
        if partial_automation:
            self._modes, self._cycle = self.pa_modes, tuple(m.id for m in self.pa_modes)
        else:
            self._modes, self._cycle = (Mode(0, "manual", True),), (0,)
        self._auto_table = np.zeros((len(self._modes), len(ACTION_NAMES)), np.float32)
        if partial_automation:
            for mode, action in self.automatic.items():
                self._auto_table[mode] = action
        cells = [f"height_map.{r}.{c}" for r in range(height_map) for c in range(height_map)]
        self._state_names = (*COMMON_STATE, *self.task_state, *cells)

    @property
    def config(self) -> dict[str, Any]:
        return {"partial_automation": self._partial_automation, "max_steps": self._max_steps,
                "height_map": self.height_map}

    @property
    def modes(self) -> tuple[Mode, ...]:
        return self._modes

    @property
    def cycle(self) -> tuple[int, ...]:
        return self._cycle

    @property
    def state_names(self) -> tuple[str, ...]:
        return self._state_names

    @property
    def environment_state_names(self) -> tuple[str, ...]:
        return self._state_names[len(BUCKET_STATE):]

    @property
    def action_names(self) -> tuple[str, ...]:
        return ACTION_NAMES

    @property
    def action_units(self) -> tuple[str, ...]:
        return ACTION_UNITS

    @property
    def action_policy_inputs(self) -> tuple[str, ...]:
        return self._state_names

    @property
    def fps(self) -> int:
        return round(1 / CONTROL_PERIOD)

    @property
    def max_steps(self) -> int:
        return self._max_steps

    def make_env(self, render_mode: str | None = None):
        return gymnasium.make(self.env_id, height_map=self.height_map, render_mode=render_mode,
                              max_episode_steps=self._max_steps)

    # State layout, for operators and analysis ------------------------------------------------

    def index(self, name: str) -> int:
        return self._state_names.index(name)


def site_xml(site: SoilSite) -> str:
    """MJCF of a soil scene: the heightfield, the bucket and its servos, two cameras."""
    g, b = site.grid, site.bucket
    (x0, x1), (y0, y1), (z0, z1), (t0, t1) = site.limits
    z_low = float(site.base.min())
    # Room above the initial top for dumped soil; the observation space's height bounds too.
    z_high = z_low + 2.0 * float((site.base + site.initial_soil()).max() - z_low)
    cx, cy = g.x0 + g.nx * g.cell / 2, g.y0 + g.ny * g.cell / 2
    # Heightfield samples sit on its grid's vertices: spanning the cell centres puts one sample
    # on each cell.
    rx, ry = (g.nx - 1) * g.cell / 2, (g.ny - 1) * g.cell / 2
    span = max(g.nx, g.ny) * g.cell
    depth = b.capacity / (b.length * b.width)

    def servo(joint, armature, low, high):
        return (f'<intvelocity name="{joint}" joint="{joint}" kp="{armature * SERVO_OMEGA**2}" '
                f'kv="{2 * armature * SERVO_OMEGA}" actrange="{low} {high}"/>')

    def slide(joint, axis, low, high):
        return f'<joint name="{joint}" type="slide" axis="{axis}" range="{low} {high}" armature="1"/>'

    wall = 0.01 * span
    return f"""
<mujoco model="dipa_{site.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" gravity="0 0 0" integrator="implicitfast"><flag contact="disable"/></option>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/></visual>
  <asset><hfield name="soil" nrow="{g.ny}" ncol="{g.nx}" size="{rx} {ry} {z_high - z_low} {0.05 * span}"/></asset>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light pos="{cx} {cy} {2 * span}" dir="0.5 0.3 -1" directional="true"/>
    <camera name="overview" pos="{cx} {cy - 1.1 * span} {0.9 * span}" xyaxes="1 0 0 0 0.63 0.77"/>
    <camera name="top" pos="{cx} {cy} {1.5 * span}" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="soil" type="hfield" hfield="soil" pos="{cx} {cy} {z_low}" rgba="0.55 0.42 0.28 1"/>
    {site.markers}
    <body name="carriage">
      {slide("x", "1 0 0", x0, x1)}
      {slide("y", "0 1 0", y0, y1)}
      {slide("z", "0 0 1", z0, z1)}
      <geom name="arm" type="capsule" fromto="{b.length / 2} 0 {depth} {b.length / 2} 0 {depth + 0.5 * span}"
            size="{wall}" mass="0.01" rgba="0.9 0.75 0.2 1"/>
      <body name="bucket">
        <joint name="theta" type="hinge" axis="0 1 0" pos="{b.length / 2} 0 {depth}" range="{t0} {t1}"
               armature="0.1"/>
        <geom name="bucket_floor" type="box" size="{b.length / 2} {b.width / 2} {wall / 2}"
              pos="0 0 {wall / 2}" mass="0.01" rgba="0.85 0.6 0.1 1"/>
        <geom name="bucket_back" type="box" size="{wall / 2} {b.width / 2} {depth / 2}"
              pos="{b.length / 2} 0 {depth / 2}" mass="0.01" rgba="0.85 0.6 0.1 1"/>
        <geom name="bucket_side_l" type="box" size="{b.length / 2} {wall / 2} {depth / 2}"
              pos="0 {-b.width / 2} {depth / 2}" mass="0.01" rgba="0.85 0.6 0.1 1"/>
        <geom name="bucket_side_r" type="box" size="{b.length / 2} {wall / 2} {depth / 2}"
              pos="0 {b.width / 2} {depth / 2}" mass="0.01" rgba="0.85 0.6 0.1 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    {servo("x", 1.0, x0, x1)}
    {servo("y", 1.0, y0, y1)}
    {servo("z", 1.0, z0, z1)}
    {servo("theta", 0.1, t0, t1)}
  </actuator>
</mujoco>"""


class SoilEnv(OverviewRendering, gymnasium.Env):
    """The env of a soil task; subclasses set ``site``, define ``_success`` and, when they add
    state dimensions, ``_task_observation`` and ``task_state_bounds``. The Gymnasium docstring
    is on each subclass."""

    metadata = {"render_modes": ["rgb_array", "depth_array"], "render_fps": 10}
    height_views = {"height": "top"}
    site: ClassVar[SoilSite]
    task_state_bounds: ClassVar[tuple[tuple[float, float], ...]] = ()
    """(low, high) of each of the subclass's state dimensions."""

    def __init__(self, height_map: int = 0, render_mode: str | None = None, width: int = 320,
                 height: int = 240):
        import mujoco

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None, 'rgb_array' or 'depth_array', got {render_mode!r}")
        site = self.site
        if not 0 <= height_map <= min(site.grid.shape):
            raise ValueError(f"height_map must be from 0 to {min(site.grid.shape)}, got {height_map!r}")
        self._mujoco = mujoco
        self.render_mode = render_mode
        self._render_size = (height, width)
        self._renderer = None
        self.model = mujoco.MjModel.from_xml_string(site_xml(site))
        self.data = mujoco.MjData(self.model)
        self.soil = SoilModel(site.grid, site.base, site.bucket, repose_angle=site.repose_angle)
        self.height_map = height_map
        self.density = DENSITY
        self.pile_centre = site.pile_centre

        hfield = self.model.hfield("soil")
        self._hfield_low = float(self.model.geom("soil").pos[2])
        self._hfield_scale = 1.0 / float(hfield.size[2])
        self._hfield = self.model.hfield_data[hfield.adr[0]:hfield.adr[0] + hfield.nrow[0] * hfield.ncol[0]]
        self._pile_cells = np.flatnonzero(site.pile_region)
        xs, ys = site.grid.centres()
        self._pile_xy = np.stack([xs.ravel()[self._pile_cells], ys.ravel()[self._pile_cells]], axis=1)
        self._action_limit = np.array(site.action_limit, np.float64)

        self.action_space = gymnasium.spaces.Box(-np.float32(site.action_limit), np.float32(site.action_limit),
                                                 dtype=np.float32)
        z_low, z_high = self._hfield_low, self._hfield_low + float(hfield.size[2])
        velocity = [(-2 * v, 2 * v) for v in site.action_limit]
        pile = [(site.limits[0][0] - 1, site.limits[0][1] + 1), (site.limits[1][0] - 1, site.limits[1][1] + 1),
                (z_low, z_high)]
        # The joint ranges are soft constraints: a joint driven into one goes a little past it.
        pose = [(low - 0.05, high + 0.05) for low, high in site.limits]
        bounds = [*pose, *velocity, (0.0, 1.0), *pile, (0.0, MAX_EXCAVATIONS), (z_low, z_high),
                  *self.task_state_bounds, *[(z_low, z_high)] * height_map**2]
        low, high = np.array(bounds, np.float32).T
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)

    # Hooks -------------------------------------------------------------------------------------

    def _task_observation(self) -> np.ndarray:
        """The subclass's state dimensions (``task_state_bounds``), from ``self.soil``."""
        return np.empty(0)

    def _success(self, obs: np.ndarray) -> bool:
        raise NotImplementedError

    # Gymnasium ---------------------------------------------------------------------------------

    def _observation(self) -> np.ndarray:
        soil, data = self.soil, self.data
        heights = soil.height.ravel()[self._pile_cells]
        top = int(np.argmax(heights))
        common = [*data.qpos, *data.qvel, soil.load / soil.bucket.capacity, *self._pile_xy[top], heights[top],
                  soil.excavations, soil.ahead_height(*data.qpos[:2])]
        parts = [np.array(common), self._task_observation()]
        if self.height_map:
            parts.append(block_means(soil.height, self.height_map).ravel())
        return np.concatenate(parts).astype(np.float32)

    def _write_hfield(self) -> None:
        np.multiply(self.soil.height.ravel() - self._hfield_low, self._hfield_scale, out=self._hfield,
                    casting="unsafe")
        np.clip(self._hfield, 0.0, 1.0, out=self._hfield)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        site = self.site
        self._mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = site.start
        self.data.act[:] = site.start
        self.density = DENSITY + float(self.np_random.uniform(-DENSITY_NOISE, DENSITY_NOISE))
        self.pile_centre = site.pile_centre
        if site.pile_shift:
            shift = self.np_random.uniform(-site.pile_shift, site.pile_shift, 2)
            self.pile_centre = (site.pile_centre[0] + float(shift[0]), site.pile_centre[1] + float(shift[1]))
        self.soil.reset(site.base + site.initial_soil(self.pile_centre), self.density)
        self._mujoco.mj_forward(self.model, self.data)
        self._write_hfield()
        return self._observation(), {"is_success": False, "density": self.density,
                                     "pile_centre": self.pile_centre}

    def step(self, action):
        self.data.ctrl[:] = np.clip(np.asarray(action, np.float64), -self._action_limit, self._action_limit)
        self._mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.soil.step(*self.data.qpos)
        self._write_hfield()
        obs = self._observation()
        success = self._success(obs)
        return obs, float(success), success, False, {"is_success": success, "density": self.density,
                                                     "pile_centre": self.pile_centre}

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = self._mujoco.Renderer(self.model, *self._render_size)
            if self.render_mode == "depth_array":
                self._renderer.enable_depth_rendering()
        self._prepare(self._renderer)
        self._renderer.update_scene(self.data, camera="overview" if self.render_mode == "rgb_array" else "top")
        return self._renderer.render()

    def _prepare(self, renderer) -> None:
        # A renderer keeps the heightfield it was created with until told to upload it again
        # (mujoco.Renderer exposes no call for that, hence its private context).
        renderer._gl_context.make_current()
        self._mujoco.mjr_uploadHField(self.model, renderer._mjr_context, self.model.hfield("soil").id)

    def _height_range(self, camera: str) -> tuple[float, float]:
        """The top camera looks straight down: the heightfield's top and bottom, as depths."""
        above = float(self.model.camera(camera).pos[2])
        return above - (self._hfield_low + 1.0 / self._hfield_scale), above - self._hfield_low


def cone(grid: SoilGrid, centre: tuple[float, float], height: float, radius: float) -> np.ndarray:
    """(ny, nx) depth of a conical pile (m); keep its slope below the angle of repose."""
    xs, ys = grid.centres()
    return height * np.maximum(0.0, 1.0 - np.hypot(xs - centre[0], ys - centre[1]) / radius)


def area_mask(grid: SoilGrid, bounds: tuple[float, float, float, float]) -> np.ndarray:
    """(ny, nx) bool: cells whose centres lie in (x_min, x_max, y_min, y_max)."""
    xs, ys = grid.centres()
    x0, x1, y0, y1 = bounds
    return (xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1)


def area_outline(name: str, bounds: tuple[float, float, float, float], z: float, rgba: str) -> str:
    """Four thin visual strips around an area, at height z."""
    x0, x1, y0, y1 = bounds
    t = 0.01 * max(x1 - x0, y1 - y0)
    return "\n".join(
        f'<geom name="{name}_{i}" type="box" size="{sx} {sy} {t}" pos="{px} {py} {z}" rgba="{rgba}"/>'
        for i, (sx, sy, px, py) in enumerate((((x1 - x0) / 2 + t, t, (x0 + x1) / 2, y0 - t),
                                              ((x1 - x0) / 2 + t, t, (x0 + x1) / 2, y1 + t),
                                              (t, (y1 - y0) / 2, x0 - t, (y0 + y1) / 2),
                                              (t, (y1 - y0) / 2, x1 + t, (y0 + y1) / 2))))
