"""`gripper-twin` subcommands of the twin: `render`, `export-valve-stl`, `record` and `calibrate`.

    gripper-twin render --out rig.png [--width 800 --height 600] [--valve-deg 30]
    gripper-twin export-valve-stl valve.stl
    gripper-twin record --port /dev/ttyUSB0 --out rec/ [--duration 120]     # or --backend sim [--params F]
    gripper-twin calibrate rec/ --out calibrated.toml [--fit KEY,KEY...]

Both build on the generated model: the picture is the MuJoCo scene (headless through EGL), the
STL is the very valve mesh the simulation uses, in millimetres for the slicer.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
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


    r = subparsers.add_parser(
        "record", help="run a fixed, safe excitation script on the rig and log every poll (for calibrate)",
        description="Steps and sweeps every joint inside the rig's limits, lowers each fingertip between two "
        "prongs and pushes one, resets the valve with the XL330 and lets it spin down, logging every poll "
        "(time, goals, positions, valve). Writes DIR/polls.npz and DIR/meta.json; a fault ends the recording "
        "cleanly with what it has.")
    r.add_argument("--out", type=Path, required=True, help="folder for polls.npz and meta.json")
    r.add_argument("--duration", type=float, default=120.0, metavar="S", help="seconds to record (default 120)")
    r.add_argument("--backend", default="real", help="real (default) or sim (the twin, e.g. with --params)")
    r.add_argument("--port", default=None, help="serial port of the rig (backend real), e.g. /dev/ttyUSB0")
    r.add_argument("--params", type=Path, default=None, metavar="FILE", help="parameter overlay (backend sim)")
    r.set_defaults(handler=_record)

    c = subparsers.add_parser(
        "calibrate", help="fit the twin's parameters to recordings of a rig (writes a parameter overlay)",
        description="Replays the recorded commands in the twin and fits the chosen parameters by box-constrained "
        "nonlinear least squares on the recorded joint and valve trajectories (mujoco.sysid's optimizer and "
        "confidence intervals). Prints and writes every fitted value with its 95 % interval and its nominal "
        "value, the replay error before and after, and a figure of recorded vs simulated traces.")
    c.add_argument("recordings", nargs="+", type=Path, help="folders written by `gripper-twin record`")
    c.add_argument("--out", type=Path, required=True, help="the overlay to write (.toml), for --params")
    c.add_argument("--fit", default=None, metavar="KEY,KEY", help="entries to fit (default: twin.calibrate.DEFAULT_FIT)")
    c.add_argument("--max-iters", type=int, default=30, help="optimizer iterations (default 30)")
    c.add_argument("--fit-loads", action="store_true",
                   help="fit the recorded Present Loads too: they tell the servos' P gain from their stall torque, which "
                        "positions alone confuse (docs/results/control-sensing/)")
    c.add_argument("--pool-different-rigs", action="store_true",
                   help="fit one twin to recordings whose meta.json names different rigs (refused without it)")
    c.set_defaults(handler=_calibrate)


def _record(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from twin.backend import BackendFault, RigUnavailableError, make_backend
    from twin.recording import PollRecorder, excite, recording_meta

    if not args.duration > 0:
        raise ValueError(f"--duration must be > 0 seconds, got {args.duration}")
    options: dict = {}
    if args.backend == "sim":
        if args.port is not None:
            raise ValueError("--port is an option of the real rig; leave it out with --backend sim")
        if args.params is not None:
            options["params"] = args.params
    else:
        if args.params is not None:
            raise ValueError("--params changes the simulated twin; with --backend real record the rig as it is")
        if args.port is not None:
            options["port"] = args.port
        options["fault_log"] = args.out
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        backend = make_backend(args.backend, **options)
    except RigUnavailableError as exc:
        print(f"gripper-twin record: cannot start on the {args.backend} backend: {exc}", file=sys.stderr)
        return 3
    recorder = PollRecorder().attach(backend)
    ended, code = "complete", 0
    bar = tqdm(total=args.duration, unit="s", desc=f"recording ({args.backend})", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s")
    try:
        excite(backend, args.duration, progress=lambda t: bar.update(t - bar.n))
    except (BackendFault, RigUnavailableError) as exc:
        ended, code = f"stopped by a fault: {exc}", 3
        print(f"gripper-twin record: the rig faulted ({exc}); saving what was recorded", file=sys.stderr)
    except KeyboardInterrupt:
        ended, code = "interrupted", 130
    finally:
        bar.close()
        recorder.detach()
        rec = recorder.recording(recording_meta(backend, args.backend, ended,
                                                options.get("params") and _overlay_dict(options["params"])))
        rec.save(args.out)
        backend.close()
    print(f"recorded {rec.duration_s:.1f} s: {len(rec.joint_t)} polls, {len(rec.goal_t)} goal writes -> "
          f"{args.out}/polls.npz, meta.json ({ended})")
    return code


def _overlay_dict(path: Path) -> dict:
    from twin.sim.overlay import ParamOverlay

    return ParamOverlay.load(path).to_dict()


def _calibrate(args: argparse.Namespace) -> int:
    from twin.calibrate import DEFAULT_FIT, calibrate

    keys = [k.strip() for k in args.fit.split(",") if k.strip()] if args.fit else list(DEFAULT_FIT)
    if args.out.suffix != ".toml":
        raise ValueError(f"--out must name a .toml file (a parameter overlay), got {args.out}")
    if args.max_iters < 1:
        raise ValueError(f"--max-iters must be >= 1, got {args.max_iters}")
    result = calibrate(args.recordings, keys, max_iters=args.max_iters, pool_different_rigs=args.pool_different_rigs,
                       use_loads=args.fit_loads)
    written = result.write(args.out)
    print(result.report())
    print(f"wrote {', '.join(str(p) for p in written)}")
    return 0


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
