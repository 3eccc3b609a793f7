"""Headless pictures of the twin (an OpenGL context: MUJOCO_GL=egl)."""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import NDArray


class Camera:
    """One offscreen renderer of `model`, made on the first picture and remade for another size."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._renderer: mujoco.Renderer | None = None
        self._made_for: tuple[int, int, bool] | None = None  # (width, height, multisample)

    def render(self, data: mujoco.MjData, width: int, height: int, camera: str,
               reflection: bool = True, multisample: bool = True) -> NDArray[np.uint8]:
        """An RGB picture (uint8, H x W x 3) of `data` from the model's camera `camera`; without
        `reflection` the floor mirrors nothing (MuJoCo's reflection pass doubles a frame's cost),
        without `multisample` the edges are not anti-aliased (the model's `offsamples` set aside:
        software rendering draws such a frame ~2.5x faster)."""
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            cams = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ValueError(f"no camera {camera!r} in the model; cameras: {', '.join(cams) or 'none'}")
        if width < 1 or height < 1:
            raise ValueError(f"picture size must be positive, got {width} x {height}")
        r = self._renderer
        if r is None or self._made_for != (width, height, multisample):
            if r is not None:
                r.close()
            vis = self.model.vis.global_
            vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
            quality = self.model.vis.quality
            samples = quality.offsamples
            if not multisample:  # read once, when the context is made: set aside for it only
                quality.offsamples = 0
            try:
                r = self._renderer = mujoco.Renderer(self.model, height=height, width=width)
            finally:
                quality.offsamples = samples
            self._made_for = (width, height, multisample)
        r.update_scene(data, camera=camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(reflection)
        return r.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._made_for = None
