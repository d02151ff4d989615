"""Offscreen rendering shared by the MuJoCo envs: ``render`` from a scene's ``overview`` camera,
and ``render_cameras``, the frames of named views that ``dipa collect --camera`` records."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

MAX_CAMERA_WIDTH, MAX_CAMERA_HEIGHT = 640, 480
"""The offscreen buffer every scene declares (MuJoCo's default): no camera frame is larger."""


class OverviewRendering:
    """``render``, ``render_cameras`` and ``close`` for an env with ``model``, ``data``,
    ``render_mode``, ``_mujoco`` (the module), ``_render_size`` (height, width) and
    ``_renderer = None``. Renderers are made on first use, so envs that never render pay nothing."""

    height_views: ClassVar[dict[str, str]] = {}
    """Views shown as grey height images: name → the MJCF camera whose depth they show
    (brighter is higher, over the range ``_height_range`` gives)."""

    _camera_renderer = None

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = self._mujoco.Renderer(self.model, *self._render_size)
        self._prepare(self._renderer)
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render()

    def camera_names(self) -> tuple[str, ...]:
        """The views ``render_cameras`` knows: the MJCF's named cameras and ``height_views``."""
        model = self.model
        return tuple(model.camera(i).name for i in range(model.ncam)) + tuple(self.height_views)

    def render_cameras(self, names, width: int, height: int) -> dict[str, np.ndarray]:
        """One (height, width, 3) uint8 frame of each view in ``names``, of the scene as it is now."""
        unknown = [n for n in names if n not in self.camera_names()]
        if unknown:
            raise ValueError(f"no camera {unknown[0]!r}; this scene has {', '.join(self.camera_names())}")
        if not (0 < width <= MAX_CAMERA_WIDTH and 0 < height <= MAX_CAMERA_HEIGHT):
            raise ValueError(f"camera frames are at most {MAX_CAMERA_WIDTH}×{MAX_CAMERA_HEIGHT}, got {width}×{height}")
        renderer = self._camera_renderer
        if renderer is None or (renderer.height, renderer.width) != (height, width):
            if renderer is not None:
                renderer.close()
            renderer = self._camera_renderer = self._mujoco.Renderer(self.model, height, width)
        self._prepare(renderer)
        frames = {}
        for name in names:
            camera = self.height_views.get(name)
            if camera is None:
                renderer.update_scene(self.data, camera=name)
                frames[name] = renderer.render()
                continue
            renderer.enable_depth_rendering()
            try:
                renderer.update_scene(self.data, camera=camera)
                depth = renderer.render()
            finally:
                renderer.disable_depth_rendering()
            near, far = self._height_range(camera)
            grey = np.clip((far - depth) / (far - near), 0.0, 1.0) * 255.0
            frames[name] = np.repeat(np.rint(grey).astype(np.uint8)[..., None], 3, axis=2)
        return frames

    def _prepare(self, renderer) -> None:
        """Called before a renderer draws (a scene whose geometry changes uploads it here)."""

    def _height_range(self, camera: str) -> tuple[float, float]:
        """(nearest, farthest) depth in metres that a height view of ``camera`` spans."""
        raise NotImplementedError

    def close(self):
        for attr in ("_renderer", "_camera_renderer"):
            renderer = getattr(self, attr)
            if renderer is not None:
                renderer.close()
                setattr(self, attr, None)
