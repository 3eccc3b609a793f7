"""The MuJoCo twin: `ServoSim` (physics + servo firmware emulation) and `SimBackend`.

Headless machines render through EGL: MUJOCO_GL must be chosen before `mujoco` is first
imported, so it is set here (only when unset and no display is available).
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
