"""The twin's rig camera: frames rendered from the model's `rig_camera`, as the rig's USB camera
would take them (twin.camera.FrameSource).

MuJoCo renders the pinhole picture with the lab's intrinsics (the camera's focalpixel /
principalpixel / resolution, twin.modelgen.export); `twin.camera.LensModel` puts the lab's
distortion and the sensor's noise on it ([camera] noise_std, which an overlay or --randomize may
change, like the lighting: twin.sim.overlay). The noise comes from its own generator, seeded with
the episode (`seed`), so a seeded episode sees the same frames.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import mujoco
import numpy as np
from numpy.typing import NDArray

from twin.camera import CameraIntrinsics, Frame, LensModel
from twin.modelgen.params import GripperParams
from twin.sim.model import RIG_CAMERA
from twin.sim.physics import ServoSim
from twin.sim.render import Camera

NOISE_STREAM = 0x43414D  # keeps the camera's noise apart from any other use of a seed


class SimCamera:
    """Frames of the present twin (`sim()`: the backend rebuilds it for a randomised episode).

    With a `lock` (the virtual rig's world lock, held while a packet moves the world) the state is
    copied under it and drawn outside it, so a frame never holds up the bus for its ~0.1 s, by a
    renderer of this camera's own: an OpenGL context is current in the thread that drew with it,
    so the thread that serves the frames (hardware.camera.FrameServer) draws them and `close`s it."""

    def __init__(self, sim: Callable[[], ServoSim], params: GripperParams | None = None,
                 lock: threading.Lock | None = None) -> None:
        self._sim = sim
        self._lock = lock
        self._snapshot: mujoco.MjData | None = None
        self._snapshot_of: ServoSim | None = None
        self._own: Camera | None = None
        self._nominal = params or GripperParams.load()
        self.intrinsics = CameraIntrinsics.from_params(self._nominal)
        self.lens = LensModel(self.intrinsics)
        self.rng = np.random.default_rng(NOISE_STREAM)

    def seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng([int(seed), NOISE_STREAM])

    def pinhole(self, sim: ServoSim | None = None, data: mujoco.MjData | None = None) -> NDArray[np.uint8]:
        """The undistorted, noiseless picture (the renderer's own) of `data` (default: the sim's)."""
        sim = sim or self._sim()
        renderer = sim.camera
        if self._lock is not None:
            if self._own is None or self._own.model is not sim.model:
                self.close()
                self._own = Camera(sim.model)
            renderer = self._own
        # No floor reflection: it halves the frame's cost, and the floor shows only at the frame's
        # edges. No multisampling: ~2.5x cheaper again, and the valve's reading is the same (ArUco's
        # corners are whole-pixel contour points, refined by nothing: 72 angles read identically);
        # the lens's bilinear remap and the pixels' area averaging smooth the edges anyway.
        return renderer.render(sim.data if data is None else data, self.intrinsics.width, self.intrinsics.height,
                               RIG_CAMERA, reflection=False, multisample=False)

    def close(self) -> None:
        """Release this camera's own renderer (with a lock only; call it in the drawing thread)."""
        if self._own is not None:
            self._own.close()
            self._own = None

    def read_frame(self) -> Frame:
        sim = self._sim()
        data = None
        if self._lock is not None:
            with self._lock:
                if self._snapshot is None or self._snapshot_of is not sim:
                    self._snapshot, self._snapshot_of = mujoco.MjData(sim.model), sim
                mujoco.mj_copyData(self._snapshot, sim.model, sim.data)
            data = self._snapshot
        t_s = float(sim.data.time if data is None else data.time)
        image = self.lens.distort(self.pinhole(sim, data))
        std = sim.params.si("camera.noise_std", self._nominal)
        return Frame(LensModel.noisy(image, std, self.rng), t_s)
