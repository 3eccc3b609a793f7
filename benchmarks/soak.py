"""Soak: `train --backend real` on the virtual rig under mixed faults, killed and resumed, accounted for.

    .venv/bin/python benchmarks/soak.py --minutes 30 --out runs/soak [--json docs/results/soak.json]

A virtual rig (`gripper-twin virtual-rig`, the kinematic world, faults at random rates: lost,
corrupt and late status packets, overloads, vanishing servos) serves a TD3 training through the
real backend. During the soak the trainer is SIGKILLed twice and the rig is stopped once while
the trainer runs (its pty goes away as a pulled cable's device does; a new rig on a new port, as
the cable plugged in again); each time the training goes on with `--resume`. The soak ends with a
last SIGKILL and a short resume that finishes the run (final test, summary.json).

At the end every transition is accounted for: train.csv's episodes are consecutive and their
lengths add up to the run's steps, which equal the checkpoint's counter and the replay buffer's
rows. And every injected fault: each rig is stopped with SIGTERM, so that it reports every fault it
injected with its time (its stderr, `<out>/rig-N.log`), and each is set against faults.csv
(`account_faults`): a servo fault (overload, vanish) was detected on that servo, or named by the
recovery under way when it struck, or struck in the last seconds before a SIGKILL cut the trainer
off; no fault was detected that no injected fault explains (a late answer taken for an answer would
be one). Lost, corrupt and late packets are no faults: they are set against the bus's counts in
faults.csv's episode-summary rows (retried as lost / corrupt, late answers dropped), which miss
only the episodes a SIGKILL cut short.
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
sys.path.insert(0, str(REPO))
from hardware.virtual.process import RigProcess, RigProcessError  # noqa: E402

GRIPPER_TWIN = str(REPO / ".venv" / "bin" / "gripper-twin") if (REPO / ".venv" / "bin" / "gripper-twin").exists() \
    else (shutil.which("gripper-twin") or "gripper-twin")
# A vanish lasts 1 s: past the bus's retries with their late windows (~0.25-0.3 s, hardware.config),
# so that it is a fault on any load (a shorter one may be ridden through, as tests/test_hw_e2e_train.py
# says). A late answer goes out 51 ms late (the rig's default: past the SDK's time-out, inside the
# bus's late window).
FAULTS = "drop=0.004,crc=0.002,late=0.004,overload=0.004,vanish=0.002:1.0"
SERVO_FAULTS = {"overload": "overload", "overheat": "overheat", "voltage": "voltage", "vanish": "lost"}
RECOVERY_SLACK_S = 0.05  # a fault may strike a poll a moment before its recovery's first row
CUT_BY_KILL_S = 5.0  # a servo fault this close before a SIGKILL may never have been polled
DETECT_WITHIN_S = 10.0  # a fault is seen at the next poll: within a step, or after the recovery under way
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
FAULT_LINE = re.compile(r"fault (\w+) on servo (\d+) at goal write (\d+) \(monotonic ([\d.]+) s\)")
LATE_IN_SUMMARY = re.compile(r"late packets dropped: (\d+)")
RETRIED_IN_SUMMARY = re.compile(r"packets retried: \d+ \(([^)]*)\)")


def start_rig(seed: int, log_path: Path) -> RigProcess:
    """A rig whose stderr goes to `log_path` (hardware.virtual.process: never a pipe)."""
    try:
        return RigProcess.start(["--world", "kinematic", "--faults", f"seed={seed},{FAULTS}"], log_path=log_path)
    except RigProcessError as exc:
        raise SystemExit(f"soak: {exc}") from None


def stop_rig(rig: RigProcess, log_path: Path) -> list[dict]:
    """Stop a rig with SIGTERM (its pty goes, as a pulled cable's device does); the faults it says it
    injected."""
    rig.stop()
    return injected_faults(log_path)


def injected_faults(log_path: Path) -> list[dict]:
    """The faults a stopped rig's log says it injected: kind, servo, goal write and monotonic time."""
    return [{"kind": k, "servo": int(sid), "goal_write": int(n), "t": float(t)}
            for k, sid, n, t in FAULT_LINE.findall(log_path.read_text())]


def reanalyse(out: Path, kills: list[float]) -> dict:
    """`account_faults` again over a finished soak's folder (its rigs' logs and faults.csv), with the
    trainer's SIGKILL times (`kills_monotonic_s` of its JSON)."""
    injected = [f for log in sorted(out.glob("rig-*.log")) for f in injected_faults(log)]
    return account_faults(out / "run", injected, kills)


def trainer(port: str, run: Path, cfg: Path, steps: int, resume: bool, log) -> subprocess.Popen:
    argv = [GRIPPER_TWIN, "train", "--algo", "td3", "--task", "90", "--backend", "real", "--port", port,
            "--steps", str(steps), "--run-dir", str(run), "--config", str(cfg), "--no-progress"]
    return subprocess.Popen(argv + (["--resume"] if resume else []), stdout=log, stderr=log, text=True)


def account(run: Path) -> dict:
    """What the run holds: episodes, steps, buffer rows, faults logged, rig health (last session)."""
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


def account_faults(run: Path, injected: list[dict], kills: list[float]) -> dict:
    """Every injected fault set against faults.csv (times: both processes' CLOCK_MONOTONIC).

    A servo fault is `detected` (a first detection, attempt 0, of its kind on its servo, within
    DETECT_WITHIN_S after it with no SIGKILL between, each detection matched once; an error bit whose
    status could not be read is detected as "hardware-error" and matches any error kind), `absorbed`
    (a recovery under way when it struck named its servo: a scan's detection or a failed attempt,
    inside that recovery; or it struck just before another fault's recovery and that recovery's scan
    named its servo within DETECT_WITHIN_S), or `cut` (it struck
    within CUT_BY_KILL_S before a SIGKILL of the trainer and no detection came before the kill);
    anything else is `unaccounted`. A detection no injected servo fault explains (its kind on its
    servo, injected before it and after the previous such detection) is `unexplained`: a late or
    lost packet taken for a servo fault would be one. The port fault of a stopped rig is explained
    by the stop."""
    from hardware.bus import UNKNOWN_HARDWARE_ERROR
    from hardware.fault_log import read_fault_log
    from hardware.virtual.faults import ERROR_KINDS

    rows = read_fault_log(run / "faults.csv")
    t_of = lambda r: float(r["monotonic_s"])  # noqa: E731
    firsts = [r for r in rows if r["action"] == "detected" and r["attempt"] == "0"]
    recovered = [r for r in rows if r["action"] == "recovered"]
    windows = []
    for d in firsts:  # each first detection's recovery: up to its "recovered" (or the next detection)
        end = next((t_of(r) for r in recovered if t_of(r) >= t_of(d)), float("inf"))
        windows.append((t_of(d) - RECOVERY_SLACK_S, end + RECOVERY_SLACK_S))
    named = [r for r in rows if (r["action"] == "detected" and r["attempt"] != "0") or r["action"] == "attempt-failed"]
    outcome: dict[str, list] = {"detected": [], "absorbed": [], "cut": [], "unaccounted": []}
    used: set[int] = set()
    pending: list[tuple[str, str, float, float]] = []  # servo, kind, injected, its recovery's end
    for f in sorted((f for f in injected if f["kind"] in SERVO_FAULTS), key=lambda f: f["t"]):
        kind, sid, t = SERVO_FAULTS[f["kind"]], str(f["servo"]), f["t"]
        kinds = (kind, UNKNOWN_HARDWARE_ERROR) if kind in ERROR_KINDS else (kind,)
        match = next((i for i, d in enumerate(firsts) if i not in used and d["servo_id"] == sid and d["kind"] in kinds
                      and t - RECOVERY_SLACK_S <= t_of(d) <= t + DETECT_WITHIN_S
                      and not any(t <= k <= t_of(d) for k in kills)), None)
        if match is not None:
            used.add(match)
            pending.append((sid, kind, t, windows[match][1]))
            outcome["detected"].append(f)
        elif any(a <= t <= b and any(r["servo_id"] == sid and a <= t_of(r) <= b for r in named) for a, b in windows):
            outcome["absorbed"].append(f)  # the recovery under way found it (a scan, a failed attempt)
        elif any(r["servo_id"] == sid and t - RECOVERY_SLACK_S <= t_of(r) <= t + DETECT_WITHIN_S
                 and not any(t <= k <= t_of(r) for k in kills) for r in named):
            outcome["absorbed"].append(f)  # struck just before another fault's recovery, whose scan found it
        elif any(s == sid and k == kind and t0 <= t <= end for s, k, t0, end in pending):
            outcome["absorbed"].append(f)  # its servo had that fault already, not yet recovered
        elif any(0 <= k - t <= CUT_BY_KILL_S for k in kills):
            outcome["cut"].append(f)
        else:
            outcome["unaccounted"].append(f)
    unexplained = [{"servo": d["servo_id"], "kind": d["kind"], "t": t_of(d), "detail": d["detail"]}
                   for i, d in enumerate(firsts) if i not in used and d["kind"] != "port"]
    # packets: what the rigs injected against what the bus counted (episode-summary rows)
    late_dropped, retried = 0, {"lost": 0, "corrupt": 0}
    for r in rows:
        if r["action"] != "episode-summary":
            continue
        m = LATE_IN_SUMMARY.search(r["detail"])
        late_dropped += int(m.group(1)) if m else 0
        m = RETRIED_IN_SUMMARY.search(r["detail"])
        for part in (m.group(1).split(", ") if m and m.group(1) != "none" else []):
            k, _, v = part.partition("=")
            retried[k] = retried.get(k, 0) + int(v)
    count = lambda kind: sum(f["kind"] == kind for f in injected)  # noqa: E731
    return {
        "servo_faults_injected": sum(f["kind"] in SERVO_FAULTS for f in injected),
        "servo_faults": {k: len(v) for k, v in outcome.items()},
        "servo_faults_unaccounted": outcome["unaccounted"],
        "servo_faults_cut_by_a_kill": outcome["cut"],
        "detections_unexplained": unexplained,
        "port_faults": sum(d["kind"] == "port" for d in firsts),
        "packets": {"drop_injected": count("drop"), "retried_as_lost": retried.get("lost", 0),
                    "crc_injected": count("crc"), "retried_as_corrupt": retried.get("corrupt", 0),
                    "late_injected": count("late"), "late_dropped": late_dropped},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=Path("runs/soak"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reanalyse", metavar="S1,S2,...", default=None,
                    help="account a finished soak in --out again, given its SIGKILL times (kills_monotonic_s)")
    args = ap.parse_args(argv)
    if args.reanalyse is not None:
        text = json.dumps(reanalyse(args.out, [float(k) for k in args.reanalyse.split(",")]), indent=1)
        print(text)
        if args.json is not None:
            args.json.write_text(text + "\n")
        return 0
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
    rig_log = args.out / f"rig-{rig_seed}.log"
    rig = start_rig(rig_seed, rig_log)
    port = rig.port
    injected: list[dict] = []
    kills: list[float] = []  # monotonic times of the trainer's SIGKILLs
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
            kills.append(time.monotonic())
            events.append({"t_s": round(time.monotonic() - t0), "event": "SIGKILL trainer"})
        else:
            injected += stop_rig(rig, rig_log)
            events.append({"t_s": round(time.monotonic() - t0), "event": "rig stopped (its pty gone)"})
            proc.wait(timeout=600)  # it finds its port gone and stops cleanly (exit 3), checkpoint saved
            events.append({"t_s": round(time.monotonic() - t0), "event": f"trainer exited {proc.returncode}"})
            rig_seed += 1
            rig_log = args.out / f"rig-{rig_seed}.log"
            rig = start_rig(rig_seed, rig_log)
            port = rig.port
        proc = trainer(port, run, cfg, steps, True, log)
    while time.monotonic() - t0 < total_s and proc.poll() is None:
        time.sleep(1.0)
    # the end: a last SIGKILL, then a short resume that finishes the run (its final test, summary.json)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kills.append(time.monotonic())
    from training.run import checkpoint as ckpt

    done = int(ckpt.load(run, {})[0]["counters"]["total_steps"])
    events.append({"t_s": round(time.monotonic() - t0), "event": f"SIGKILL trainer at checkpoint step {done}"})
    final = trainer(port, run, cfg, done + 40, True, log)
    final.wait(timeout=900)
    events.append({"t_s": round(time.monotonic() - t0), "event": f"resumed to {done + 40} steps, exit {final.returncode}"})
    injected += stop_rig(rig, rig_log)
    by_kind: dict[str, int] = {}
    for f in injected:
        by_kind[f["kind"]] = by_kind.get(f["kind"], 0) + 1
    result = {"minutes": round((time.monotonic() - t0) / 60, 1), "faults_spec": FAULTS, "events": events,
              "rigs": rig_seed, "injected": by_kind, **account(run), "accounting": account_faults(run, injected, kills),
              "kills_monotonic_s": [round(k, 3) for k in kills]}  # to account again from the folder
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    ok = (final.returncode == 0 and result["episodes_consecutive"] and result["steps_in_train_csv"] == result["steps_counted"]
          == result["buffer_rows"])
    acc = result["accounting"]
    faults_ok = not acc["servo_faults_unaccounted"] and not acc["detections_unexplained"]
    print("every transition accounted for" if ok else "TRANSITIONS DO NOT ADD UP", file=sys.stderr)
    print("every injected servo fault accounted for, no detection unexplained" if faults_ok
          else "FAULTS UNACCOUNTED FOR (see accounting)", file=sys.stderr)
    return 0 if ok and faults_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
