"""The real backend against the virtual rig over a pseudo-terminal, through dynamixel_sdk itself.

Every test runs the full path: DynamixelBackend -> dynamixel_sdk (PortHandler, GroupSyncWrite,
GroupSyncRead...) -> pty -> the virtual rig's Protocol 2.0 firmware -> the MuJoCo ServoSim.
"""

import numpy as np
import pytest

from hardware.backend import DynamixelBackend
from hardware.bus import RigConnectionError
from hardware.config import LED_BLUE, LED_GREEN, LED_RED
from hardware.operator import NoOperator
from hardware.virtual.rig import VirtualRig
from twin.backend import make_backend
from twin.rig import RigConfig
from twin.task_def import STRICT
from twin.units import angular_distance_deg, xl320_step_to_deg

FAST_RECOVERY = dict(reboot_interval_s=0.01, boot_grace_s=0.01, boot_timeout_s=1.0, operator=NoOperator())


@pytest.fixture
def rig():
    with VirtualRig() as r:
        yield r


@pytest.fixture
def backend(rig, tmp_path):
    be = DynamixelBackend(port=rig.port, fault_log=tmp_path, **FAST_RECOVERY)
    # The strict definition's stall rule: a blocked move ends in ~50 ms of the rig's wall time,
    # not the lab's 5 s (the step rule itself is ServoBackend's, tested in tests/test_sim_backend.py)
    be.set_step_rule(STRICT.step_rule)
    yield be
    be.close()


def test_connect_configures_every_servo_as_the_rig_needs(rig, backend):
    r = backend.rig
    assert backend.connected and backend.joint_read == "sync"
    for j, sid in enumerate(r.joint_ids):
        s = rig.servo(sid)
        assert s.peek("torque_enable") == 1
        assert s.peek("torque_limit") == r.torque_limit_raw == 200
        assert s.peek("moving_speed") == r.speed_limit_raw == 200
        assert s.peek("min_position_limit") == r.joint_min_step[j]
        assert s.peek("max_position_limit") == r.joint_max_step[j]
        assert s.peek("led") == (LED_RED, LED_GREEN, LED_BLUE)[j // 3]
    valve = rig.servo(r.valve_id)
    assert valve.peek("torque_enable") == 0 and valve.peek("operating_mode") == 3
    assert rig.stats.instructions["PING"] >= 10


def test_the_real_backend_is_registered_as_backend_real(rig):
    be = make_backend("real", port=rig.port, **FAST_RECOVERY)
    try:
        assert isinstance(be, DynamixelBackend)
    finally:
        be.close()


def test_a_step_is_one_sync_write_then_sync_reads_and_one_valve_read(rig, backend):
    backend.home()
    target = np.array([10.0, -40.0, 40.0, -10.0, -40.0, 40.0, 5.0, -40.0, 40.0])
    before = rig.stats.instructions.copy()
    report = backend.move_joints(target)
    delta = rig.stats.instructions - before
    assert delta["SYNC_WRITE"] == 1
    assert delta["SYNC_READ"] >= 1 and delta["READ"] == 1  # the valve encoder once, at the end
    assert set(delta) <= {"SYNC_WRITE", "SYNC_READ", "READ"}
    assert report.converged and report.fault is None
    present = np.array([rig.servo(sid).peek("present_position") for sid in backend.rig.joint_ids])
    assert np.all(np.abs(present - np.array(report.goal_step)) <= backend.rig.goal_tolerance_step)
    # The observation comes from the step's own reads: no more bus traffic.
    after_step = rig.stats.instructions.copy()
    joints = backend.read_joints_deg()
    valve = backend.read_valve_deg()
    assert rig.stats.instructions == after_step
    assert np.allclose(joints, xl320_step_to_deg(present), atol=0.3 * 3)
    assert 0.0 <= valve < 360.0


def test_goals_are_clamped_to_the_joint_limits_whatever_is_asked(rig, backend):
    r = backend.rig
    report = backend.move_joints(np.full(9, 1000.0))  # far beyond every max
    assert report.goal_step == r.joint_max_step
    for j, sid in enumerate(r.joint_ids):
        assert rig.servo(sid).peek("goal_position") == r.joint_max_step[j]
    report = backend.move_joints(np.full(9, -1000.0))
    assert report.goal_step == r.joint_min_step
    # Even the raw hook clamps: nothing outside the limits ever goes on the wire.
    backend.io.write_goal_steps(np.array([0, 1023, 5, 1023, 0, 1023, 0, 1023, 3]))
    backend.bus.ping(1)  # a round trip: the rig has handled the (unanswered) Sync Write before it
    goals = [rig.servo(sid).peek("goal_position") for sid in r.joint_ids]
    assert all(lo <= g <= hi for g, lo, hi in zip(goals, r.joint_min_step, r.joint_max_step))
    assert goals[1] == r.joint_max_step[1] and goals[0] == r.joint_min_step[0]


def test_valve_reset_drives_the_valve_then_lets_it_go(rig, backend):
    backend.home()
    for angle in (200.0, 15.0, 350.0):
        reading = backend.reset_valve(angle)
        assert angular_distance_deg(reading, angle) <= backend.rig.valve_reset_tolerance_deg
        assert rig.servo(backend.rig.valve_id).peek("torque_enable") == 0
        assert angular_distance_deg(backend.read_valve_deg(), angle) <= backend.rig.valve_reset_tolerance_deg


def test_homing_returns_to_the_home_pose(rig, backend):
    backend.move_joints(np.array([40.0, -30.0, 10.0, -40.0, -30.0, 10.0, 40.0, -30.0, 10.0]))
    report = backend.home()
    assert report.converged and report.goal_step == backend.rig.home_step
    present = np.array([rig.servo(sid).peek("present_position") for sid in backend.rig.joint_ids])
    assert np.all(np.abs(present - np.array(backend.rig.home_step)) <= backend.rig.goal_tolerance_step)


def test_a_missing_servo_is_named_with_what_answered():
    virtual = RigConfig(valve_id=11)  # the encoder is on ID 11, the backend expects 10
    with VirtualRig(rig=virtual) as r:
        with pytest.raises(RigConnectionError) as err:
            DynamixelBackend(port=r.port, **FAST_RECOVERY)
    msg = str(err.value)
    assert "ID 10 (valve encoder, XL330-M077-T) did not answer" in msg
    assert "1=XL-320" in msg and "check" in msg.lower()


def test_a_servo_of_the_wrong_model_is_named():
    virtual = RigConfig(joint_ids=(1, 2, 3, 4, 5, 6, 7, 8, 10), valve_id=9)  # ID 9 and 10 swapped
    with VirtualRig(rig=virtual) as r:
        with pytest.raises(RigConnectionError, match=r"ID 9 \(finger3_tip\) answered as XL330-M077-T"):
            DynamixelBackend(port=r.port, **FAST_RECOVERY)


def test_no_rig_at_all_and_bad_options_are_clear_errors():
    with pytest.raises(RigConnectionError, match="cannot open the servo bus on /dev/no-such-u2d2"):
        DynamixelBackend(port="/dev/no-such-u2d2")
    with pytest.raises(ValueError, match="unknown option.*reboot_interval"):
        DynamixelBackend(port="/dev/null", reboot_intervall_s=1.0)
    with pytest.raises(ValueError, match="baudrate 12345"):
        DynamixelBackend(port="/dev/null", baudrate=12345)


def test_sync_read_matches_per_servo_reads_and_single_mode_works(rig):
    be = DynamixelBackend(port=rig.port, joint_read="single", **FAST_RECOVERY)
    try:
        be.home()
        single = be.io.read_joint_steps()
        values = be.bus.sync_read("present_position", be.rig.joint_ids)
        assert np.array_equal(single, [values[sid] for sid in be.rig.joint_ids])
        before = rig.stats.instructions["SYNC_READ"]
        be.move_joints(np.zeros(9))
        assert rig.stats.instructions["SYNC_READ"] == before  # single mode: READs only
    finally:
        be.close()


def test_random_steps_across_the_range_on_the_virtual_rig_raise_no_fault(rig, backend):
    # Random targets across the whole range, fingers hitting the valve. The strict definition's
    # stall rule (the fixture's) ends a blocked step within ~50 ms; the lab's plain rule would wait
    # out its 5 s of wall time, as the lab's rig did (benchmarks/bus_speed.py reports step times).
    rng = np.random.default_rng(0)
    backend.home()
    reports = [backend.move_joints(rng.uniform(backend.rig.joint_min_deg, backend.rig.joint_max_deg)) for _ in range(8)]
    assert all(r.fault is None for r in reports)
    assert not all(r.converged for r in reports)  # some were blocked: the stall rule was exercised


def test_realtime_rig_ties_simulated_time_to_wall_time():
    import time

    with VirtualRig(realtime=True) as rig:
        be = DynamixelBackend(port=rig.port, **FAST_RECOVERY)
        try:
            be.home()
            t_sim0, t0 = rig.world.time_s, time.monotonic()
            report = be.move_joints(np.array([30.0, -40.0, 40.0, -30.0, -40.0, 40.0, 30.0, -40.0, 40.0]))
            wall, sim = time.monotonic() - t0, rig.world.time_s - t_sim0
        finally:
            be.close()
    assert report.fault is None and report.duration_s > 0.1  # a 30 deg move at 133 deg/s takes real time
    assert abs(sim - wall) < 0.02 + 0.05 * wall  # within a 10 ms tick or so
