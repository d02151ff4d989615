"""Offscreen rendering from a scene's ``overview`` camera, shared by the MuJoCo envs."""

from __future__ import annotations


class OverviewRendering:
    """``render`` and ``close`` for an env with ``model``, ``data``, ``render_mode``,
    ``_mujoco`` (the module), ``_render_size`` (height, width) and ``_renderer = None``.
    The renderer is made on first use, so envs that never render pay nothing."""

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = self._mujoco.Renderer(self.model, *self._render_size)
        self._renderer.update_scene(self.data, camera="overview")
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
