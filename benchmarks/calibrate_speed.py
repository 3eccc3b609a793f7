"""How long calibration takes, and how well it recovers a rig that is not the nominal twin.

Records DURATION seconds of the excitation script on a "rig" (by default the twin with valve
friction x2.5, servos 20 % weaker and the prongs 5 mm lower), then calibrates the default set of
parameters (twin.calibrate.DEFAULT_FIT) from the nominal twin and prints, in one run: the wall
time of the calibration against the target (a 2-minute recording in <= 5 minutes on 2 cores),
each parameter's true, nominal and fitted value with its error, and the replay error before and
after.

    .venv/bin/python benchmarks/calibrate_speed.py [--duration 120] [--rig FILE] [--realtime-virtual-rig]

`--realtime-virtual-rig` records through the real backend on a virtual rig (`--realtime` clock,
the overlay behind it) instead of the sim backend: wall-clock timing, bus delays and all.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.virtual.process import RigProcess  # noqa: E402
from twin.calibrate import DEFAULT_FIT, calibrate  # noqa: E402
from twin.modelgen.params import UNIT_TO_SI, GripperParams  # noqa: E402
from twin.sim.overlay import ParamOverlay  # noqa: E402

DEFAULT_RIG = {
    "valve": {"frictionloss": {"value": 0.015, "unit": "N m"}},
    "xl320": {"stall_torque": {"value": 0.312, "unit": "N m"}},
    "finger": {"plate_height_above_prongs": {"value": 149, "unit": "mm"}},
}
TARGET_S = 300.0


def record(out: Path, duration_s: float, rig_toml: Path, realtime: bool) -> None:
    gt = [sys.executable, "-m", "training.cli"]
    if not realtime:
        subprocess.run([*gt, "record", "--backend", "sim", "--params", str(rig_toml), "--out", str(out),
                        "--duration", str(duration_s)], check=True, capture_output=True)
        return
    with RigProcess.start(["--realtime", "--params", str(rig_toml)]) as rig:
        subprocess.run([*gt, "record", "--port", rig.port, "--out", str(out), "--duration", str(duration_s)],
                       check=True, capture_output=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--rig", type=Path, default=None, help="overlay of the 'rig' (default: x2.5 friction, -20 %, -5 mm)")
    ap.add_argument("--realtime-virtual-rig", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rig_toml = args.rig or Path(tmp) / "rig.toml"
        if args.rig is None:
            rig_toml.write_text(ParamOverlay.load(DEFAULT_RIG).to_toml())
        truth = ParamOverlay.load(rig_toml)
        t0 = time.perf_counter()
        record(Path(tmp) / "rec", args.duration, rig_toml, args.realtime_virtual_rig)
        print(f"recorded {args.duration:.0f} s ({'virtual rig, realtime' if args.realtime_virtual_rig else 'sim backend'}) "
              f"in {time.perf_counter() - t0:.1f} s")
        result = calibrate([Path(tmp) / "rec"], list(DEFAULT_FIT))
    nominal = GripperParams.load()
    print(f"\n{'parameter':34s} {'true':>10s} {'nominal':>10s} {'fitted':>10s} {'error':>8s}")
    for f in result.fitted:
        section, name = f.key.split(".")
        true_si = truth.si(f.key, nominal)
        err = (f.value_si - true_si) / true_si
        u = UNIT_TO_SI[f.unit]
        print(f"{f.key:34s} {true_si / u:10.4g} {f.nominal_si / u:10.4g} {f.value_si / u:10.4g} {err:+8.1%}")
    b, a = result.error_before[0], result.error_after[0]
    print(f"\nreplay error: joints {b['joints_rms_step']} -> {a['joints_rms_step']} steps RMS "
          f"({a['joints_rms_step'] / b['joints_rms_step']:.2f}x), valve {b['valve_rms_deg']} -> {a['valve_rms_deg']} deg RMS "
          f"({a['valve_rms_deg'] / b['valve_rms_deg']:.2f}x)")
    print(f"calibration of a {args.duration:.0f} s recording: {result.seconds:.1f} s, {result.iterations} iterations "
          f"({result.seconds / TARGET_S:.2f}x of the {TARGET_S:.0f} s target)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
