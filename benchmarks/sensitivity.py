"""What a lab should measure first: how much each uncertain number moves a trained policy's success.

Every range of a randomisation file (default: models/randomize.toml) is set to its low and then
its high end, one at a time, all else nominal, and two things are measured on that twin:

- physics, no policy: how far one scripted finger push turns the valve (a fingertip lowered
  between two prongs, its base joint swung three times; tests/test_sim_physics.py's recipe), and
- with RUN given: the success rate of that run's last policy (`gripper-twin evaluate RUN --params
  ...`, --steps per test; 1000 = 20 episodes, whose binomial spread is +-0.1 at 0.5).

The parameters are printed in order of the largest change: measure the first first.

    .venv/bin/python benchmarks/sensitivity.py [RUN] [--randomize FILE] [--steps 1000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from twin.modelgen.params import UNIT_TO_SI, GripperParams  # noqa: E402
from twin.sim.overlay import ParamOverlay  # noqa: E402
from twin.sim.randomize import Randomization  # noqa: E402


def success(run: Path, steps: int, overlay: dict | None, tmp: Path, label: str) -> float:
    """The run's policy on the twin with `overlay` ({} or None: nominal). Its files in the run are
    evaluate-sim-sensitivity-*.csv/json, beside (not over) the run's own evaluate-sim.json."""
    path = tmp / f"sensitivity-{label}.toml"
    path.write_text(ParamOverlay.load(overlay or {}).to_toml())
    extra = ["--params", str(path)]
    out = subprocess.run([sys.executable, "-m", "training.cli", "evaluate", str(run), "--steps", str(steps), *extra],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return float(json.loads(out.stdout)["success_rate"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, nargs="?", default=None)
    ap.add_argument("--randomize", default="default")
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args()
    nominal = GripperParams.load()
    ranges = Randomization.load(args.randomize).ranges
    results = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        base_push = push_deg(None)
        base = success(args.run, args.steps, None, tmp, "nominal") if args.run else None
        for r in ranges:
            section, name = r.key.split(".")
            unit = nominal.entries[section][name].unit
            ends = []
            for end in (r.lo, r.hi):
                si = {"scale": nominal[section][name] * end, "offset": nominal[section][name] + end * UNIT_TO_SI[r.unit],
                      "range": end * UNIT_TO_SI[r.unit]}[r.kind]
                value = si / UNIT_TO_SI[unit]
                overlay = {section: {name: {"value": value, "unit": unit}}}
                rate = success(args.run, args.steps, overlay, tmp, f"{name}-{end}") if args.run else None
                ends.append((value, push_deg(overlay), rate))
            swing = max(abs(d - base_push) for _, d, _ in ends)
            rate_swing = max(abs(x - base) for _, _, x in ends) if args.run else None
            results.append((swing, r.key, unit, ends, rate_swing))
            print(f"{r.key}: {ends}", file=sys.stderr)
    print(f"\nnominal twin: one scripted push turns the valve {base_push:.1f} deg"
          + (f"; {args.run}'s policy succeeds {base:.2f} ({args.steps} steps per test)" if args.run else "") + "\n")
    print("| measure | low end: value, push, success | high end: value, push, success | largest change of the push |"
          + (" of success |" if args.run else ""))
    print("| --- | --- | --- | --- |" + (" --- |" if args.run else ""))
    for swing, key, unit, ends, rate_swing in sorted(results, key=lambda x: -x[0]):
        cells = [f"{v:.4g} {unit}, {d:.1f} deg, {'-' if x is None else f'{x:.2f}'}" for v, d, x in ends]
        print(f"| `{key}` | {cells[0]} | {cells[1]} | {swing:.1f} deg |" + (f" {rate_swing:.2f} |" if args.run else ""))
    return 0


def push_deg(overlay: dict | None) -> float:
    """Degrees one scripted finger push turns the valve on the twin with `overlay`."""
    from twin.recording import lowered_pose
    from twin.sim.backend import SimBackend
    from twin.units import xl320_deg_to_step

    be = SimBackend(params=overlay)
    be.reset_valve(45.0)  # prongs at +-45 deg either side of finger 1
    rig = be.rig
    lowered = lowered_pose(rig, 0)
    be.move_to_steps(lowered)
    start = be.read_valve_deg()
    for base_deg in (10.0, 20.0, 30.0):
        goal = lowered.copy()
        goal[0] = int(xl320_deg_to_step(base_deg))
        be.move_to_steps(rig.clamp_steps(goal))
    turned = (be.read_valve_deg() - start + 180.0) % 360.0 - 180.0
    be.close()
    return float(turned)


if __name__ == "__main__":
    sys.exit(main())
