"""End to end: `gripper-twin train --backend real --port <pty>` on the virtual rig, faults injected.

The virtual rig runs as its own process (`gripper-twin virtual-rig --faults ...`), training runs
through the real backend and dynamixel_sdk. The run must complete, log every injected fault and
its recovery in faults.csv, and its CSVs must show no lost or duplicated episode.
"""

import csv
import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from hardware.fault_log import read_fault_log
from hardware.virtual.process import RigProcess

GRIPPER_TWIN = shutil.which("gripper-twin") or str(Path(__file__).resolve().parents[1] / ".venv/bin/gripper-twin")

# task_def strict: its stall rule ends a blocked step in ~50 ms of wall time where the lab's plain
# rule waits 5 s as the lab's rig did; the fault handling under test is the same under both.
# paper_test_steps = 0: no paper's final test. Its 1000 steps, more than any of these runs trains,
# took the velocity run past its 600 s on a loaded 2-core machine; tests/test_paper_test.py tests it.
CONFIG = """
task_def = "strict"
exploration_steps = 30
max_episode_steps = 10
eval_every_episodes = 3
final_test_steps = 10
paper_test_steps = 0
updates_per_step = 1
batch_size = 16
hidden_sizes = [32, 32]
checkpoint_every_episodes = 2

[backend_options]
reboot_interval_s = 0.05
boot_grace_s = 0.02
boot_timeout_s = 2.0
"""

# A vanished servo is a fault once it outlasts the bus's retries (their late windows included,
# ~0.25-0.3 s; hardware.config): each vanish here lasts 1 s, so that no load rides one through.
FAULTS = "seed=4,overload=5@8,drop=3@20,crc=8@33,vanish=7@47:1.0"

pytestmark = pytest.mark.heavy  # whole training runs (make test-all)


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def start_rig(faults, *extra):
    rig = RigProcess.start(["--faults", faults, *extra])
    return rig, rig.port


def stop_rig(rig):
    code = rig.stop(timeout_s=20)
    err = rig.log_text()
    assert code == 0, err
    found = re.findall(r"fault (\w+) on servo (\d+) at goal write (\d+) \(monotonic ([\d.]+) s\)", err)
    stop_rig.status_packets = int(re.search(r"(\d+) status packets", err).group(1))  # type: ignore[attr-defined]
    return [(kind, int(sid), int(k), float(t)) for kind, sid, k, t in found]


def train(port, run_dir, cfg_path, steps):
    return subprocess.run(
        [GRIPPER_TWIN, "train", "--algo", "td3", "--task", "90", "--backend", "real", "--port", port,
         "--steps", str(steps), "--run-dir", str(run_dir), "--config", str(cfg_path), "--no-progress"],
        capture_output=True, text=True, timeout=600,
    )


def check_run(run_dir, injected, steps, every_fault_its_own=True):
    # Training: consecutive episodes, none lost or twice, steps adding up.
    rows = read_csv(run_dir / "train.csv")
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert sum(int(r["length"]) for r in rows) == int(rows[-1]["total_steps"]) == steps
    # Each episode's total is the one before plus its own transitions. An episode whose first step
    # faulted kept none (length 0, flagged): its total repeats the one before, as it should.
    totals = [int(r["total_steps"]) for r in rows]
    assert totals == list(np.cumsum([int(r["length"]) for r in rows]))
    assert all(r["fault"] == "1" for r in rows if r["length"] == "0")
    flagged = sum(int(r["fault"]) for r in rows)
    for name in ("eval.csv", "final_test.csv"):
        if (run_dir / name).exists():
            flagged += sum(int(r["fault"]) for r in read_csv(run_dir / name))
    # Faults: every injected servo fault detected, every detection recovered; a lost, corrupt or
    # late packet is retried inside its transaction, so it is no fault of its own.
    log_rows = read_fault_log(run_dir / "faults.csv")
    detections = [r for r in log_rows if r["action"] == "detected" and r["attempt"] == "0"]
    recovered = [r for r in log_rows if r["action"] == "recovered"]
    assert len(recovered) == len(detections)
    windows = [(float(d["monotonic_s"]), float(r["monotonic_s"])) for d, r in zip(detections, recovered)]
    for kind, servo, _, t in injected:
        expected_kind = {"drop": "lost", "crc": "corrupt", "vanish": "lost"}.get(kind, kind)
        own = any(r["servo_id"] == str(servo) and r["kind"] == expected_kind for r in detections)
        if kind in ("drop", "crc", "late"):
            vanished = any(k == "vanish" and s == servo for k, s, *_ in injected)  # its own "lost" detection
            assert not own or vanished or not every_fault_its_own, ("a single bad packet was taken for a fault", kind, servo, t)
            continue
        # With random faults one may strike while a recovery is already under way (a ping in
        # its scan, a poll of its homing): that recovery absorbs it.
        absorbed = any(a - 0.05 <= t <= b + 0.05 for a, b in windows)
        assert own or (absorbed and not every_fault_its_own), (kind, servo, t)
    health = json.loads((run_dir / "summary.json").read_text())["rig_health"]
    if any(kind in ("drop", "crc") for kind, *_ in injected):
        assert sum(health["packets_retried"].values()) >= 1
    assert health["faults"] == len(detections) and health["recoveries"] == len(recovered)
    summaries = [r for r in log_rows if r["action"] == "episode-summary"]
    assert len(summaries) >= len(rows)  # one per episode: training, evaluation and test episodes
    seq = [r["action"] for r in log_rows]
    for i, r in enumerate(log_rows):  # each detection's recovery completes before the next fault
        if r["action"] == "detected" and r["attempt"] == "0":
            rest = seq[i + 1:]
            nxt = next((j for j, x in enumerate(rest) if x == "detected" and log_rows[i + 1 + j]["attempt"] == "0"), len(rest))
            assert "recovered" in rest[:nxt]
    # Episodes the faults ended are flagged (faults during resets are recovered inside the backend).
    assert (1 if detections else 0) <= flagged <= len(detections)
    return rows, log_rows


def test_short_training_on_the_virtual_rig_with_faults(tmp_path):
    check = subprocess.run([GRIPPER_TWIN, "train", "--help"], capture_output=True, text=True)
    assert check.returncode == 0 and "--port" in check.stdout, check.stderr
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG)
    run_dir = tmp_path / "run"
    rig, port = start_rig(FAULTS)
    try:
        result = train(port, run_dir, cfg, steps=60)
    finally:
        injected = stop_rig(rig)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert sorted(k for k, *_ in injected) == ["crc", "drop", "overload", "vanish"]
    check_run(run_dir, injected, steps=60)


def test_longer_training_with_random_faults(tmp_path):
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG.replace("max_episode_steps = 10", "max_episode_steps = 25"))
    run_dir = tmp_path / "run"
    rig, port = start_rig("seed=9,drop=0.0003,crc=0.0003,overload=0.01")
    try:
        result = train(port, run_dir, cfg, steps=300)
    finally:
        injected = stop_rig(rig)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert len(injected) >= 5
    check_run(run_dir, injected, steps=300, every_fault_its_own=False)


def packet_loss_run(tmp_path, steps, episode_steps):
    """A run on a bus that loses 1 % of its status packets and corrupts 0.5 % (the issue's target)."""
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG.replace("max_episode_steps = 10", f"max_episode_steps = {episode_steps}"))
    run_dir = tmp_path / "run"
    rig, port = start_rig("seed=21,drop=0.01,crc=0.005")
    try:
        result = train(port, run_dir, cfg, steps=steps)
    finally:
        injected = stop_rig(rig)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    rows, log_rows = check_run(run_dir, injected, steps=steps)
    summary = json.loads((run_dir / "summary.json").read_text())
    health = summary["rig_health"]
    lost = sum(1 for kind, *_ in injected if kind == "drop")
    corrupt = sum(1 for kind, *_ in injected if kind == "crc")
    assert lost >= 5 and corrupt >= 2  # the bus really was that bad...
    assert health["packets_retried"].get("lost", 0) >= lost // 2  # ...and its packets were sent for again
    assert not any(r["action"] == "reboot" for r in log_rows)  # no reboot for a lost packet
    assert summary["fault_episodes"] == 0 and all(r["fault"] == "0" for r in rows)
    return summary


def test_training_on_a_bus_that_loses_packets_keeps_its_transitions(tmp_path):
    packet_loss_run(tmp_path, steps=80, episode_steps=10)


def test_500_steps_on_a_bus_that_loses_packets(tmp_path):
    summary = packet_loss_run(tmp_path, steps=500, episode_steps=50)
    assert summary["total_steps"] == 500


def test_a_pulled_cable_stops_the_run_cleanly_and_resume_goes_on_from_a_new_port(tmp_path):
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG + "max_recovery_attempts = 2\nport_reopen_timeout_s = 0.3\n")
    run_dir = tmp_path / "run"
    rig, port = start_rig("seed=1")
    proc = subprocess.Popen(
        [GRIPPER_TWIN, "train", "--backend", "real", "--port", port, "--steps", "60", "--run-dir", str(run_dir),
         "--config", str(cfg), "--no-progress"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(read_csv(run_dir / "train.csv") if (run_dir / "train.csv").exists() else []) < 2:
            time.sleep(0.05)
        rig.kill()  # the cable is out: the pty and its device vanish mid-episode
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err[-3000:]
    assert "the rig is unavailable" in err and "--resume" in err and "Traceback" not in err, err[-3000:]
    log_rows = read_fault_log(run_dir / "faults.csv")
    assert any(r["kind"] == "port" and r["action"] == "detected" for r in log_rows)
    assert any(r["action"] == "reopen-port" and r["outcome"] == "failed" for r in log_rows)
    assert log_rows[-1]["action"] in ("given-up", "episode-summary")
    assert any(r["action"] == "given-up" for r in log_rows)
    assert (run_dir / "checkpoint.pt").exists()
    stopped = read_csv(run_dir / "train.csv")
    assert len(stopped) >= 2

    rig2, port2 = start_rig("seed=2")  # plugged in again: the device may come back under a new name
    try:
        result = subprocess.run(
            [GRIPPER_TWIN, "train", "--resume", "--port", port2, "--run-dir", str(run_dir), "--no-progress"],
            stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    finally:
        stop_rig(rig2)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = read_csv(run_dir / "train.csv")
    assert rows[:len(stopped)] == stopped  # nothing done before the stop was lost or redone
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert sum(int(r["length"]) for r in rows) == int(rows[-1]["total_steps"]) == 60


def test_the_readmes_fault_example_completes_recovering_the_overload_and_the_vanished_servo(tmp_path):
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG)
    run_dir = tmp_path / "run"
    rig, port = start_rig("seed=1,drop=0.01,overload=5@40,vanish=7@80:2")  # as in README.md
    try:
        result = train(port, run_dir, cfg, steps=90)
    finally:
        injected = stop_rig(rig)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    kinds = {(kind, servo) for kind, servo, *_ in injected}
    assert ("overload", 5) in kinds and ("vanish", 7) in kinds
    rows, log_rows = check_run(run_dir, injected, steps=90)
    detected = {(r["kind"], r["servo_id"]) for r in log_rows if r["action"] == "detected" and r["attempt"] == "0"}
    assert detected == {("overload", "5"), ("lost", "7")}  # the two servo faults, and no lost packet


def test_fault_soak_every_kind_at_once(tmp_path):
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG.replace("max_episode_steps = 10", "max_episode_steps = 20"))
    run_dir = tmp_path / "run"
    spec = ("seed=13,drop=0.01,crc=0.005,late=0.005,overload=0.01,overheat=0.005,voltage=0.005,vanish=0.005:1.0,"
            "encoder-delay=0.02")
    rig, port = start_rig(spec)
    try:
        result = train(port, run_dir, cfg, steps=600)  # a few thousand position polls
    finally:
        injected = stop_rig(rig)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert {kind for kind, *_ in injected} >= {"drop", "crc", "late", "overload"}
    health = json.loads((run_dir / "summary.json").read_text())["rig_health"]
    assert sum(health["packets_late_by_servo"].values()) >= 1  # late answers were seen as such
    # a few thousand polls of ten servos (how many depends on the machine's load: the step rule's
    # timeout and stall window are wall time)
    assert stop_rig.status_packets >= 20_000
    check_run(run_dir, injected, steps=600, every_fault_its_own=False)


def test_velocity_control_with_loads_trains_on_the_virtual_rig_with_faults(tmp_path):
    """`--control velocity --observe load` through the CLI, the real backend and dynamixel_sdk; touch is
    refused on the real backend (no reader is on the bus), naming what to do."""
    cfg = tmp_path / "config.toml"
    cfg.write_text(CONFIG)
    run_dir = tmp_path / "run"
    rig, port = start_rig("seed=5,overload=4@30,drop=2@60", "--touch-port", "0")
    touch_line = rig.read_line()
    assert touch_line.startswith("touch-port "), rig.log_text()
    touch_port = touch_line.split()[1]
    try:
        result = subprocess.run(
            [GRIPPER_TWIN, "train", "--algo", "td3", "--task", "90", "--backend", "real", "--port", port, "--steps", "40",
             "--control", "velocity", "--observe", "load", "--run-dir", str(run_dir), "--config", str(cfg), "--no-progress"],
            capture_output=True, text=True, timeout=600)
        touch = subprocess.run(
            [GRIPPER_TWIN, "train", "--backend", "real", "--port", port, "--steps", "40", "--observe", "touch",
             "--run-dir", str(tmp_path / "touch"), "--no-progress"], capture_output=True, text=True, timeout=120)
        with_sensors = subprocess.run(
            [GRIPPER_TWIN, "train", "--algo", "td3", "--backend", "real", "--port", port, "--steps", "20",
             "--observe", "touch", "--touch-port", touch_port, "--run-dir", str(tmp_path / "sensors"),
             "--config", str(cfg), "--no-progress"], capture_output=True, text=True, timeout=600)
    finally:
        injected = stop_rig(rig)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert touch.returncode == 2 and "touch_reader" in touch.stderr and "Traceback" not in touch.stderr, touch.stderr
    assert with_sensors.returncode == 0, with_sensors.stdout[-3000:] + with_sensors.stderr[-3000:]
    sensors = json.loads((tmp_path / "sensors" / "config.json").read_text())["config"]
    assert sensors["observe"] == ["touch"] and sensors["backend_options"]["touch_port"] == int(touch_port)
    config = json.loads((run_dir / "config.json").read_text())["config"]
    assert config["control"] == "velocity" and config["observe"] == ["load"]
    check_run(run_dir, injected, steps=40)
