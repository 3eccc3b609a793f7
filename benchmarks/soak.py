"""Soak: `train --backend real` on the virtual rig under mixed faults, killed and resumed, accounted for.

    .venv/bin/python benchmarks/soak.py --minutes 30 --out runs/soak [--json docs/results/soak.json]

A virtual rig (`gripper-twin virtual-rig`, the kinematic world, faults at random rates: lost and
corrupt status packets, overloads, vanishing servos) serves a TD3 training through the real
backend. During the soak the trainer is SIGKILLed twice and the rig once (a new rig, a new port,
as a pulled and replugged cable); each time the training goes on with `--resume`. At the end every
transition is accounted for: train.csv's episodes are consecutive and their lengths add up to the
run's steps, which equal the checkpoint's counter and the replay buffer's rows; the faults each
cleanly stopped rig says it injected are set against those the runs logged (faults.csv,
summary.json's rig_health). The soak ends with a last SIGKILL and a short resume that finishes
the run (final test, summary.json). A SIGKILLed rig says nothing of what it injected: its part is counted
from the trainer's side only.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GRIPPER_TWIN = str(REPO / ".venv" / "bin" / "gripper-twin") if (REPO / ".venv" / "bin" / "gripper-twin").exists() \
    else (shutil.which("gripper-twin") or "gripper-twin")
FAULTS = "drop=0.004,crc=0.002,overload=0.004,vanish=0.002:0.4"
CONFIG = """
task_def = "strict"
exploration_steps = 200
max_episode_steps = 20
eval_every_episodes = 10
final_test_steps = 40
updates_per_step = 1
batch_size = 32
hidden_sizes = [64, 64]
checkpoint_every_episodes = 2

[backend_options]
reboot_interval_s = 0.05
boot_grace_s = 0.02
boot_timeout_s = 2.0
"""
FAULT_LINE = re.compile(r"fault (\w+) on servo (\d+) at goal write (\d+)")


def start_rig(seed: int) -> tuple[subprocess.Popen, str]:
    rig = subprocess.Popen([GRIPPER_TWIN, "virtual-rig", "--world", "kinematic", "--faults", f"seed={seed},{FAULTS}"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    port = rig.stdout.readline().strip()
    if not port.startswith("/dev/"):
        raise SystemExit(f"soak: the virtual rig did not start: {rig.stderr.read()}")
    return rig, port


def stop_rig(rig: subprocess.Popen, kill: bool) -> dict[str, int] | None:
    """Stop a rig; the faults it injected by kind (None for a SIGKILLed rig, which reports nothing)."""
    rig.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
    _, err = rig.communicate(timeout=30)
    if kill:
        return None
    counts: dict[str, int] = {}
    for kind, _, _ in FAULT_LINE.findall(err):
        counts[kind] = counts.get(kind, 0) + 1
    return counts


def trainer(port: str, run: Path, cfg: Path, steps: int, resume: bool, log) -> subprocess.Popen:
    argv = [GRIPPER_TWIN, "train", "--algo", "td3", "--task", "90", "--backend", "real", "--port", port,
            "--steps", str(steps), "--run-dir", str(run), "--config", str(cfg), "--no-progress"]
    return subprocess.Popen(argv + (["--resume"] if resume else []), stdout=log, stderr=log, text=True)


def account(run: Path) -> dict:
    """What the run holds: episodes, steps, buffer rows, faults logged, rig health (last session)."""
    sys.path.insert(0, str(REPO))
    from hardware.fault_log import read_fault_log
    from training.io import read_csv
    from training.run import checkpoint as ckpt

    rows = read_csv(run / "train.csv")
    payload, _ = ckpt.load(run, {})
    episodes = [int(r["episode"]) for r in rows]
    log_rows = read_fault_log(run / "faults.csv")
    detected = [r for r in log_rows if r["action"] == "detected" and r["attempt"] == "0"]
    by_kind: dict[str, int] = {}
    for r in detected:
        by_kind[r["kind"]] = by_kind.get(r["kind"], 0) + 1
    return {
        "episodes": len(rows),
        "episodes_consecutive": episodes == list(range(1, len(rows) + 1)),
        "steps_in_train_csv": sum(int(r["length"]) for r in rows),
        "steps_counted": int(payload["counters"]["total_steps"]),
        "buffer_rows": int(payload["buffer"]["total_added"]),
        "fault_episodes": sum(int(r["fault"]) for r in rows),
        "faults_detected": by_kind,
        "recovered": sum(r["action"] == "recovered" for r in log_rows),
        "rig_health_last_session": json.loads((run / "summary.json").read_text()).get("rig_health")
        if (run / "summary.json").exists() else None,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=Path("runs/soak"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.out.exists():
        raise SystemExit(f"soak: {args.out} exists; give a new --out")
    args.out.mkdir(parents=True)
    cfg, run = args.out / "soak.toml", args.out / "run"
    cfg.write_text(CONFIG)
    log = open(args.out / "trainer.log", "a")
    total_s = args.minutes * 60.0
    # the kills, as fractions of the soak: trainer, trainer, rig
    plan = [(0.25, "trainer"), (0.5, "trainer"), (0.75, "rig")]
    steps = 1_000_000  # more than a soak reaches: the soak ends by time, the last session finishes cleanly
    t0 = time.monotonic()
    rig_seed = 1
    rig, port = start_rig(rig_seed)
    injected: list[dict[str, int] | None] = []
    events = []
    proc = trainer(port, run, cfg, steps, False, log)
    for frac, what in plan:
        while time.monotonic() - t0 < frac * total_s:
            if proc.poll() is not None:  # the trainer stopped by itself (a rig it could not recover)
                events.append({"t_s": round(time.monotonic() - t0), "event": f"trainer exited {proc.returncode}"})
                proc = trainer(port, run, cfg, steps, True, log)
            time.sleep(1.0)
        if what == "trainer":
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            events.append({"t_s": round(time.monotonic() - t0), "event": "SIGKILL trainer"})
        else:
            injected.append(stop_rig(rig, kill=True))
            events.append({"t_s": round(time.monotonic() - t0), "event": "SIGKILL rig"})
            proc.wait(timeout=600)  # it finds its port gone and stops cleanly (exit 3), checkpoint saved
            events.append({"t_s": round(time.monotonic() - t0), "event": f"trainer exited {proc.returncode}"})
            rig_seed += 1
            rig, port = start_rig(rig_seed)
        proc = trainer(port, run, cfg, steps, True, log)
    while time.monotonic() - t0 < total_s and proc.poll() is None:
        time.sleep(1.0)
    # the end: a last SIGKILL, then a short resume that finishes the run (its final test, summary.json)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    sys.path.insert(0, str(REPO))
    from training.run import checkpoint as ckpt

    done = int(ckpt.load(run, {})[0]["counters"]["total_steps"])
    events.append({"t_s": round(time.monotonic() - t0), "event": f"SIGKILL trainer at checkpoint step {done}"})
    final = trainer(port, run, cfg, done + 40, True, log)
    final.wait(timeout=900)
    events.append({"t_s": round(time.monotonic() - t0), "event": f"resumed to {done + 40} steps, exit {final.returncode}"})
    injected.append(stop_rig(rig, kill=False))
    result = {"minutes": round((time.monotonic() - t0) / 60, 1), "faults_spec": FAULTS, "events": events,
              "injected_by_clean_rigs": [i for i in injected if i is not None],
              "killed_rigs": sum(i is None for i in injected), **account(run)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    ok = (final.returncode == 0 and result["episodes_consecutive"] and result["steps_in_train_csv"] == result["steps_counted"]
          == result["buffer_rows"])
    print("every transition accounted for" if ok else "TRANSITIONS DO NOT ADD UP", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
