"""Does fitting the recorded Present Loads help identify the XL-320s' stall torque?

Records the excitation script (`twin.recording.excite`) on a twin that is not the nominal one (servos
20 % weaker, valve friction x2.5, P gain x1.5: a "rig" whose truth is known), then calibrates
stall torque, P gain and valve friction three ways: from positions alone, with the loads as they
were recorded, and with the loads plus uniform noise of +-LOAD_NOISE units (a real servo's reading
is not the twin's). Prints each fit's values, 95 % intervals and errors against the truth and writes
them as JSON.

    .venv/bin/python benchmarks/calibrate_loads.py --out docs/results/control-sensing/calibrate_loads.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from twin.calibrate import calibrate  # noqa: E402
from twin.recording import PollRecorder, Recording, excite, recording_meta  # noqa: E402
from twin.sim.backend import SimBackend  # noqa: E402

KEYS = ["xl320.stall_torque", "xl320.kp", "valve.frictionloss"]
LOAD_NOISE = 20  # load units, uniform +-


def truth() -> dict:
    """The recorded rig's overlay: stall torque 0.312 N m (x0.8), P gain x1.5, valve friction 0.015 N m."""
    from twin.modelgen.params import GripperParams

    nominal = GripperParams.load()
    kp_unit = nominal.entries["xl320"]["kp"].unit
    return {"xl320": {"stall_torque": {"value": 0.312, "unit": "N m"},
                      "kp": {"value": 1.5 * nominal["xl320"]["kp"] / _unit_si(kp_unit), "unit": kp_unit}},
            "valve": {"frictionloss": {"value": 0.015, "unit": "N m"}}}


def _unit_si(unit: str) -> float:
    from twin.modelgen.params import UNIT_TO_SI

    return UNIT_TO_SI[unit]


def record(out: Path, duration_s: float, params: dict) -> None:
    be = SimBackend(params=params)
    rec = PollRecorder().attach(be)
    excite(be, duration_s)
    rec.detach()
    rec.recording(recording_meta(be, "sim", "complete", params)).save(out)
    be.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=25.0, help="seconds of excitation recorded")
    parser.add_argument("--max-iters", type=int, default=15)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    params = truth()
    truth_si = {"xl320.stall_torque": 0.312, "valve.frictionloss": 0.015,
                "xl320.kp": params["xl320"]["kp"]["value"] * _unit_si(params["xl320"]["kp"]["unit"])}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        clean, noisy = Path(tmp) / "rec", Path(tmp) / "rec-noisy"
        record(clean, args.duration, params)
        rec = Recording.load(clean)
        rng = np.random.default_rng(0)
        rec.joint_load = np.clip(rec.joint_load + rng.integers(-LOAD_NOISE, LOAD_NOISE + 1, rec.joint_load.shape),
                                 -1023, 1023)
        rec.save(noisy)
        for name, rec_dir, use_loads in (("positions", clean, False), ("positions+loads", clean, True),
                                         (f"positions+loads(+-{LOAD_NOISE} noise)", noisy, True)):
            res = calibrate([rec_dir], KEYS, max_iters=args.max_iters, use_loads=use_loads)
            rows = {}
            for f in res.fitted:
                rows[f.key] = {"truth": truth_si[f.key], "fitted": f.value_si,
                               "error_pct": 100 * (f.value_si / truth_si[f.key] - 1),
                               "ci95_half_width_pct": 100 * f.half_width_si / truth_si[f.key], "identifiable": f.identifiable}
            results[name] = {"fitted": rows, "replay_error_after": res.error_after[0], "seconds": round(res.seconds, 1)}
            print(f"\n{name} ({res.seconds:.0f} s)")
            for key, r in rows.items():
                print(f"  {key:22s} truth {r['truth']:.4g}  fitted {r['fitted']:.4g}  error {r['error_pct']:+.1f} %  "
                      f"95 % interval +-{r['ci95_half_width_pct']:.1f} %")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        doc = {"command": " ".join(["benchmarks/calibrate_loads.py", *sys.argv[1:]]), "truth": params,
               "duration_s": args.duration, "results": results}
        args.out.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
