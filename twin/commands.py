"""`gripper-twin` subcommands of the twin: `render` and `export-valve-stl`.

    gripper-twin render --out rig.png [--width 800 --height 600] [--valve-deg 30]
    gripper-twin export-valve-stl valve.stl

Both build on the generated model: the picture is the MuJoCo scene (headless through EGL), the
STL is the very valve mesh the simulation uses, in millimetres for the slicer.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

MAX_PICTURE_SIDE = 4096


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help="draw the simulated rig to a PNG (headless: MUJOCO_GL=egl)")
    p.add_argument("--out", type=Path, default=Path("rig.png"), help="PNG file to write (default rig.png)")
    p.add_argument("--width", type=int, default=800, help="picture width in pixels (default 800)")
    p.add_argument("--height", type=int, default=600, help="picture height in pixels (default 600)")
    p.add_argument("--camera", default="overview", help="model camera to draw from (default overview)")
    p.add_argument("--valve-deg", type=float, default=30.0, help="valve angle to show (default 30)")
    p.add_argument("--model", type=Path, default=None, help="MJCF scene (default: the packaged models/scene.xml)")
    p.set_defaults(handler=_render)

    e = subparsers.add_parser(
        "export-valve-stl", help="write the printable valve (STL, mm) from models/gripper_params.toml"
    )
    e.add_argument("path", type=Path, help="STL file to write")
    e.add_argument("--params", type=Path, default=None, help="parameter file (default models/gripper_params.toml)")
    e.set_defaults(handler=_export_valve_stl)


def _render(args: argparse.Namespace) -> int:
    for name in ("width", "height"):
        v = getattr(args, name)
        if not 1 <= v <= MAX_PICTURE_SIDE:
            raise ValueError(f"--{name} must be 1..{MAX_PICTURE_SIDE} pixels, got {v}")
    if args.out.suffix.lower() != ".png":
        raise ValueError(f"--out must name a .png file, got {args.out}")
    if args.out.parent and not args.out.parent.exists():
        raise FileNotFoundError(f"folder {args.out.parent} does not exist; create it or choose another --out")
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # before mujoco is imported
    import matplotlib.image
    import numpy as np

    from twin.sim.physics import ServoSim

    sim = ServoSim(model_path=args.model)
    try:
        sim.reset(valve_angle_rad=float(np.deg2rad(args.valve_deg)))
        pixels = sim.render(args.width, args.height, camera=args.camera)
    finally:
        sim.close()
    matplotlib.image.imsave(args.out, pixels)
    log.info("wrote %s (%d x %d, camera %s)", args.out, args.width, args.height, args.camera)
    return 0


def _export_valve_stl(args: argparse.Namespace) -> int:
    from twin.modelgen import valve_stl_bytes
    from twin.modelgen.params import GripperParams

    if args.path.suffix.lower() != ".stl":
        raise ValueError(f"the valve file must end in .stl, got {args.path}")
    if not args.path.parent.exists():
        raise FileNotFoundError(f"folder {args.path.parent} does not exist; create it or choose another path")
    data = valve_stl_bytes(GripperParams.load(args.params))
    args.path.write_bytes(data)
    log.info("wrote %s (%d triangles, millimetres)", args.path, (len(data) - 84) // 50)
    return 0
