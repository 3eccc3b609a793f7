"""The twin as a monitor, measured: when does it warn on a drifting rig, and does it stay quiet on a steady one?

    .venv/bin/python benchmarks/twin_drift.py RUN --rig docs/results/sim-to-real/rigs/drifting.toml \\
        --episodes 80 --out runs/drift/drifting [--json docs/results/sim-to-real/drift/drifting.json]

A trained policy (RUN: a run folder with config.json and a checkpoint or policy.pt; copied to OUT,
so the committed run is not written to) drives a stand-in rig through the real backend:
`gripper-twin virtual-rig --realtime --rig RIG` (the rig's clock is the wall clock, as the
replay's is: on the default clock every prediction would be off), `gripper-twin evaluate OUT
--backend real --port P --log-polls` (the strict step rule, so that a blocked step ends in 50 ms
of rig time, not 5 s). Then each test episode's poll log is replayed in the nominal twin and fed
to the drift detector in order, exactly as `train --twin-monitor` does after each training episode
(twin.monitor.Prediction, DriftDetector): the episode at which it warns, or that it never does.
A policy that turns the valve is what makes a valve's drift visible (a random one hardly turns
it), which is why a trained policy drives the rig here and not a training from scratch.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hardware.virtual.process import RigProcess, RigProcessError  # noqa: E402
from twin.monitor import DriftDetector, Prediction  # noqa: E402
from twin.recording import Recording  # noqa: E402

RUN_FILES = ("config.json", "policy.pt", "checkpoint.pt", "summary.json")


def gripper_twin(*args: str) -> list[str]:
    return [sys.executable, "-m", "training.cli", *args]


def monitor_episodes(poll_dirs: list[Path], params: object = None) -> dict:
    """The drift detector over the episodes' poll logs, in order: what `--twin-monitor` computes."""
    detector = DriftDetector()
    valve, joints, warned = [], [], None
    for k, d in enumerate(poll_dirs):
        p = Prediction.of(Recording.load(d), params)
        valve.append(round(p.valve_rms_deg, 4))
        joints.append(round(p.joints_rms_step, 4))
        if detector.observe(p.valve_rms_deg):
            warned = k + 1  # 1-based, as the detector counts
    return {"twin_monitor": detector.summary(), "warned_at_episode": warned,
            "valve_rms_deg_by_episode": valve, "joints_rms_step_by_episode": joints}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a trained run folder (config.json + checkpoint.pt or policy.pt)")
    ap.add_argument("--rig", type=Path, required=True, help="a stand-in rig file (docs/results/sim-to-real/rigs/)")
    ap.add_argument("--episodes", type=int, default=80)
    ap.add_argument("--out", type=Path, required=True, help="where the run is copied and tested")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reanalyse", action="store_true",
                    help="do not drive the rig again: predict the episodes OUT already holds (its poll logs)")
    args = ap.parse_args()
    rig_file, out = args.rig.resolve(), args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        if (args.run / name).exists() and not (out / name).exists():
            shutil.copy2(args.run / name, out / name)
    max_steps = json.loads((out / "config.json").read_text())["config"]["max_episode_steps"]
    if args.reanalyse:
        found = sorted(out.glob("evaluate-real-strict*.json"))
        if not found:
            raise SystemExit(f"twin_drift: {out} holds no test on the rig (evaluate-real-strict*.json) to reanalyse")
        tested, rig_wall_s = json.loads(found[-1].read_text()), None
    else:
        t0 = time.monotonic()
        try:
            rig = RigProcess.start(["--realtime", "--rig", str(rig_file)])
        except RigProcessError as exc:
            raise SystemExit(f"twin_drift: {exc}") from None
        with rig:
            test = subprocess.run(gripper_twin("evaluate", str(out), "--backend", "real", "--port", rig.port,
                                               "--log-polls", "--task-def", "strict",
                                               "--steps", str(args.episodes * max_steps)),
                                  cwd=REPO, capture_output=True, text=True)
        rig_wall_s = round(time.monotonic() - t0, 1)
        if test.returncode != 0:
            print(f"twin_drift: evaluate exited {test.returncode}: {test.stderr[-2000:]}", file=sys.stderr)
            return test.returncode
        tested = json.loads(test.stdout[test.stdout.index("{"):])
    polls = sorted(d for d in (out / "polls").glob("*/test-*") if d.is_dir())
    t1 = time.monotonic()
    result = {
        "rig": str(rig_file.relative_to(REPO)) if rig_file.is_relative_to(REPO) else str(rig_file),
        "policy_run": str(args.run), "episodes": len(polls), "success_rate": tested.get("success_rate"),
        "rig_wall_s": rig_wall_s, **monitor_episodes(polls),
        "replay_wall_s": None, "command": " ".join(sys.argv),
    }
    result["replay_wall_s"] = round(time.monotonic() - t1, 1)
    print(json.dumps({k: v for k, v in result.items() if not k.endswith("_by_episode")}, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
