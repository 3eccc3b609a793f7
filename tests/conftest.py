"""Test-session settings: headless rendering unless a display is configured.

`make test` exports MUJOCO_GL=egl too; this covers a plain `pytest` in a shell without a display.
It must run before mujoco is first imported, which a conftest at the tests' root does.
"""

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"
