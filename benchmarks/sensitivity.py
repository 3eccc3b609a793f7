"""What a lab should measure first: how much each uncertain number moves a trained policy's success.

For one trained run, every range of a randomisation file (default: models/randomize.toml) is set
to its low and then its high end, one at a time, all else nominal, and the run's last policy is
tested on that twin (`gripper-twin evaluate RUN --params ...`, 1000 steps = 20 episodes). The
parameters are printed in order of the largest change of success rate: measure the first first.

    .venv/bin/python benchmarks/sensitivity.py RUN [--randomize FILE] [--steps 1000]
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
    extra: list[str] = []
    if overlay is not None:
        path = tmp / f"{label}.toml"
        path.write_text(ParamOverlay.load(overlay).to_toml())
        extra = ["--params", str(path)]
    out = subprocess.run([sys.executable, "-m", "training.cli", "evaluate", str(run), "--steps", str(steps), *extra],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return float(json.loads(out.stdout)["success_rate"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--randomize", default="default")
    ap.add_argument("--steps", type=int, default=1000)
    args = ap.parse_args()
    nominal = GripperParams.load()
    ranges = Randomization.load(args.randomize).ranges
    results = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        base = success(args.run, args.steps, None, tmp, "nominal")
        print(f"nominal twin: success {base:.2f}", file=sys.stderr)
        for r in ranges:
            section, name = r.key.split(".")
            unit = nominal.entries[section][name].unit
            ends = []
            for end in (r.lo, r.hi):
                si = {"scale": nominal[section][name] * end, "offset": nominal[section][name] + end * UNIT_TO_SI[r.unit],
                      "range": end * UNIT_TO_SI[r.unit]}[r.kind]
                value = si / UNIT_TO_SI[unit]
                rate = success(args.run, args.steps, {section: {name: {"value": value, "unit": unit}}}, tmp,
                               f"{name}-{end}")
                ends.append((value, rate))
            swing = max(abs(rate - base) for _, rate in ends)
            results.append((swing, r.key, unit, ends))
            print(f"{r.key}: {ends}", file=sys.stderr)
    print(f"\nnominal twin: success {base:.2f} ({args.steps} steps per test)\n")
    print("| measure | value at the range's low end -> success | at its high end -> success | largest change |")
    print("| --- | --- | --- | --- |")
    for swing, key, unit, ((lo, rlo), (hi, rhi)) in sorted(results, reverse=True):
        print(f"| `{key}` | {lo:.4g} {unit} -> {rlo:.2f} | {hi:.4g} {unit} -> {rhi:.2f} | {swing:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
