"""The rig's ordinary failures that must not end a run in a traceback: a second program on the
port, a closed env asked to move, goals out of range, and the bus's per-episode health rows."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import twin
from hardware.backend import DynamixelBackend
from hardware.bus import RigConnectionError, port_holders
from hardware.fault_log import read_fault_log
from hardware.operator import NoOperator
from hardware.virtual.rig import VirtualRig
from twin.backend import BackendClosedError
from twin.episode import action_to_targets_deg
from twin.rig import RigConfig

FAST = dict(reboot_interval_s=0.01, boot_grace_s=0.01, boot_timeout_s=1.0, operator=NoOperator())
TARGET = np.array([10.0, -40.0, 40.0, -10.0, -40.0, 40.0, 5.0, -40.0, 40.0])
GRIPPER_TWIN = shutil.which("gripper-twin") or str(Path(sys.executable).parent / "gripper-twin")


def test_a_second_program_on_the_port_is_refused_and_told_who_holds_it(tmp_path):
    with VirtualRig() as rig:
        be = DynamixelBackend(port=rig.port, **FAST)
        try:
            holders = port_holders(rig.port)
            assert len(holders) == 1 and holders[0].startswith(f"PID {os.getpid()} (") and "pytest" in holders[0]
            with pytest.raises(RigConnectionError, match=f"in use by PID {os.getpid()} .*Stop that one first"):
                DynamixelBackend(port=rig.port, **FAST)
            # rig-check, another process, while this one "trains": a clear refusal, exit code 2
            check = subprocess.run([GRIPPER_TWIN, "rig-check", "--port", rig.port], capture_output=True,
                                   text=True, timeout=120)
            assert check.returncode == 2 and f"in use by PID {os.getpid()}" in check.stderr, check.stderr
            assert "Traceback" not in check.stderr
            assert be.move_joints(TARGET).fault is None  # and the run's bus was not disturbed
        finally:
            be.close()
        assert port_holders(rig.port) == []  # closing lets go of the lock
        DynamixelBackend(port=rig.port, **FAST).close()


def test_a_closed_real_env_moves_nothing_and_leaves_the_rig_homed_and_relaxed(tmp_path):
    with VirtualRig() as rig:
        env = twin.make_env("90", backend="real", seed=1, port=rig.port, max_episode_steps=3,
                            fault_log=tmp_path / "faults.csv", **FAST)
        td = env.reset()
        td["action"] = torch.full((9,), 0.5)
        env.step(td)
        env.close()
        r = RigConfig()
        for j, sid in enumerate(r.joint_ids):
            servo = rig.servo(sid)
            assert servo.peek("torque_enable") == 0, f"servo {sid} still holds"
            assert abs(servo.peek("present_position") - r.home_step[j]) <= r.goal_tolerance_step
        sent = sum(rig.stats.instructions.values())
        with pytest.raises(BackendClosedError, match="closed"):
            env.reset()
        with pytest.raises(BackendClosedError, match="closed"):
            env.step(td)
        for call in (lambda: env.backend.move_joints(TARGET), env.backend.home, lambda: env.backend.reset_valve(10.0),
                     env.backend.read_joints_deg, env.backend.read_valve_deg, env.backend.connect):
            with pytest.raises(BackendClosedError, match="(?i)make a new environment"):
                call()
        env.close()  # idempotent
        assert sum(rig.stats.instructions.values()) == sent  # not one packet after close
        summaries = [row for row in read_fault_log(tmp_path / "faults.csv") if row["action"] == "episode-summary"]
        assert len(summaries) == 1 and summaries[0]["outcome"] == "ok"  # the episode's row, written by close()


def test_relax_on_close_can_be_turned_off(tmp_path):
    with VirtualRig() as rig:
        be = DynamixelBackend(port=rig.port, relax_on_close=False, **FAST)
        be.move_joints(TARGET)
        be.close()
        assert all(rig.servo(sid).peek("torque_enable") == 1 for sid in be.rig.joint_ids)


def test_the_sim_env_refuses_to_run_after_close_too():
    env = twin.make_env("90", backend="sim", seed=1)
    env.close()
    with pytest.raises(BackendClosedError):
        env.reset()


def test_actions_of_another_shape_are_an_error_not_flattened():
    rig = RigConfig()
    for shape in [(3, 3), (1, 9), (8,), (10,)]:
        with pytest.raises(ValueError, match=r"shape \(9,\)"):
            action_to_targets_deg(np.zeros(shape), rig)
    assert action_to_targets_deg(np.zeros(9), rig).shape == (9,)


def test_goal_steps_nan_is_refused_and_huge_ones_clamp_to_their_own_end():
    from twin.sim.physics import ServoSim

    rig = RigConfig()
    sim = ServoSim(rig=rig)
    try:
        with pytest.raises(ValueError, match="finite"):
            sim.set_goal_steps(np.full(9, np.nan))
        with pytest.raises(ValueError, match="finite"):
            sim.set_goal_step(0, float("inf"))
        huge = np.array([1e30, -1e30, 1e30, 1e19, -1e19, 1e19, 3e9, -3e9, 3e9])
        clamped = rig.clamp_steps(huge)
        top, bottom = np.asarray(rig.joint_max_step), np.asarray(rig.joint_min_step)
        assert (clamped == np.where(huge > 0, top, bottom)).all()  # a cast first would wrap round
        sim.set_goal_steps(huge)  # accepted, at the limits
    finally:
        sim.close()


def test_fault_specs_naming_servos_the_rig_lacks_are_refused():
    with pytest.raises(ValueError, match="names servo 12, which this rig does not have.*IDs 1, 2"):
        VirtualRig(faults="overload=12@3")
    from training.cli import main

    assert main(["virtual-rig", "--faults", "vanish=0@5:1", "--world", "kinematic"]) == 2


@pytest.mark.parametrize("found, says", [(6, "check the power and cables of servo 6,"),
                                         (None, "check the rig's power, the U2D2 and the bus cables")])
def test_the_message_on_a_lost_rig_names_the_servo_to_check(found, says):
    """issue 45, item 18: a fault that names no servo (the port failed) gave "check the servo  power";
    the servo the failed attempts found is the one to check, or the rig's power when none was."""
    from hardware.bus import BusFault
    from hardware.config import BusConfig
    from hardware.recovery import Recovery
    from twin.backend import RigUnavailableError

    class Rig:
        class io:  # noqa: N801 - the rig's I/O layer, of which recovery only invalidates the cache
            @staticmethod
            def invalidate() -> None:
                pass

    class Health:
        faults = recoveries = 0

    class StillFailing(Recovery):
        def attempt(self, fault, attempt):
            raise BusFault(f"after recovery: silent {[found] if found else []}", "verify", found)

    events = []
    recovery = StillFailing(Rig(), BusConfig(max_recovery_attempts=2), Health(), lambda *row: events.append(row),
                            NoOperator(), home=lambda: None, step_timeout_s=lambda: 5.0)
    with pytest.raises(RigUnavailableError, match="No terminal") as stop:
        recovery.recover(BusFault("the serial port failed", "port"))  # a fault that names no servo
    assert says in str(stop.value) and "servo  " not in str(stop.value)
    assert events[-1][2] == "given-up"


def test_a_failed_start_on_the_rig_leaves_no_folder_behind(tmp_path, capsys):
    """issue 45, item 18: the port that would not open left an empty folder with a .lock (and the
    rig's faults.csv, which a later sim run there kept); a folder that was there stays, emptied."""
    from training.cli import main

    for run, made in ((tmp_path / "new", False), (tmp_path / "made", True)):
        if made:
            run.mkdir()
        assert main(["train", "--backend", "real", "--port", "/dev/no-such-u2d2", "--run-dir", str(run),
                     "--steps", "10", "--no-progress"]) == 3
        assert "cannot start on the real backend" in capsys.readouterr().err
        assert run.exists() == made and (not made or list(run.iterdir()) == [])
