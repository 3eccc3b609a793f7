"""The transfer gap: policies trained on four twins, each tested on its own twin and on a "rig".

The rig is a virtual rig (the real backend over a pseudo-terminal) whose twin carries RIG, a
parameter overlay: a build that is not the nominal twin. The four runs, all TD3 on task 90 at the
paper's budget, are made beforehand (the README gives the commands):

    a  the nominal twin                          gripper-twin train ... --run-dir DIR/a-nominal
    b  the twin calibrated from a recording      ... --params DIR/calibrated.toml --run-dir DIR/b-calibrated
    c  the nominal twin, randomised              ... --randomize default --run-dir DIR/c-nominal-dr
    d  calibrated and randomised                 ... --params DIR/calibrated.toml --randomize default ...

For each run this script runs 1000-step tests (20 episodes, the run's seed) with the last policy:
on its own twin (`gripper-twin evaluate RUN`), on the rig's physics in sim (`evaluate RUN --params
RIG`) and on the virtual rig (`evaluate RUN --backend real --port P`), and prints the success rates.

    .venv/bin/python benchmarks/transfer_gap.py DIR [--rig DIR/rig.toml] [--steps 1000] [--no-virtual-rig]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hardware.virtual.process import RigProcess  # noqa: E402

RUNS = (("a-nominal", "nominal twin"), ("b-calibrated", "calibrated twin"),
        ("c-nominal-dr", "nominal + randomised"), ("d-calibrated-dr", "calibrated + randomised"))


def gripper_twin(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "training.cli", *args], capture_output=True, text=True)


def evaluate(run: Path, *extra: str) -> dict:
    out = gripper_twin("evaluate", str(run), *extra)
    if out.returncode != 0:
        raise RuntimeError(f"evaluate {run} {' '.join(extra)} failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--rig", type=Path, default=None, help="the rig's overlay (default DIR/rig.toml)")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--no-virtual-rig", action="store_true", help="skip the tests through the real backend")
    ap.add_argument("--report-only", action="store_true",
                    help="only print the table from the evaluate-*.json files the tests left in each run")
    args = ap.parse_args()
    rig_toml = args.rig or args.dir / "rig.toml"
    rows = []
    for name, what in RUNS:
        run = args.dir / name
        if not (run / "summary.json").exists():
            print(f"skipping {name}: no finished run in {run}", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        if args.report_only:  # the files of these tests at --steps (training.run.evaluate.evaluate_stem)
            from training.config import TrainConfig
            from training.run.evaluate import evaluate_stem

            cfg = TrainConfig.read(run / "config.json")
            found = [run / f"{evaluate_stem(cfg, backend, args.steps, label=label)}.json"
                     for backend, label in (("sim", None), ("sim", rig_toml.stem), ("real", None))]
            own, rig_sim, real = (json.loads(f.read_text()) if f.exists() else None for f in found)
            rows.append((name, what, own, rig_sim, real, 0.0))
            continue
        own = evaluate(run, "--steps", str(args.steps))
        rig_sim = evaluate(run, "--steps", str(args.steps), "--params", str(rig_toml))
        real = None
        if not args.no_virtual_rig:
            with RigProcess.start(["--params", str(rig_toml)]) as rig:
                real = evaluate(run, "--steps", str(args.steps), "--backend", "real", "--port", rig.port)
        rows.append((name, what, own, rig_sim, real, time.perf_counter() - t0))
        print(f"{name}: own twin {own['success_rate']}, rig physics in sim {rig_sim['success_rate']}, "
              f"virtual rig {real['success_rate'] if real else '-'} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    print("\n| TD3, task 90, trained on | its own twin | the rig's physics, in sim | the virtual rig (real backend) |")
    print("| --- | --- | --- | --- |")
    for name, what, own, rig_sim, real, _ in rows:
        cell = lambda r: "-" if r is None else f"{r['success_rate']:.2f} ({r['successes']}/{r['episodes'] - r['fault_episodes']})"  # noqa: E731
        print(f"| {what} (`{name}`) | {cell(own)} | {cell(rig_sim)} | {cell(real)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
