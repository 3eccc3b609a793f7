"""Each fault kind the virtual rig injects, and the real backend's recovery from it, end to end
over the pty and dynamixel_sdk; every fault and recovery action must reach faults.csv."""

import threading
import time
from collections import Counter

import numpy as np
import pytest

from hardware.backend import DynamixelBackend
from hardware.bus import HardwareErrorFault
from hardware.config import BusConfig
from hardware.control_table import XL320
from hardware.dynamixel_rig import DynamixelRig
from hardware.fault_log import COLUMNS, read_fault_log
from hardware.health import RigEvents
from hardware.operator import NoOperator, ScriptedOperator
from hardware.virtual.rig import VirtualRig
from twin.backend import RigUnavailableError
from twin.rig import RigConfig
from twin.units import angular_distance_deg

FAST = dict(reboot_interval_s=0.01, boot_grace_s=0.01, boot_timeout_s=1.0)
TARGET = np.array([10.0, -40.0, 40.0, -10.0, -40.0, 40.0, 5.0, -40.0, 40.0])


@pytest.fixture
def make(tmp_path):
    made = []

    def _make(faults, **options):
        rig = VirtualRig(faults=faults)
        rig.start()
        opts = {**FAST, "operator": NoOperator(), **options}
        be = DynamixelBackend(port=rig.port, fault_log=tmp_path / "faults.csv", **opts)
        made.append((rig, be))
        return rig, be

    yield _make
    for rig, be in made:
        be.close()
        rig.stop()


def rows(tmp_path):
    return read_fault_log(tmp_path / "faults.csv")


def actions(log_rows, servo_id=None):
    return [r["action"] for r in log_rows if servo_id is None or r["servo_id"] == str(servo_id)]


@pytest.mark.parametrize("kind", ["overload", "overheat", "voltage"])
def test_a_hardware_error_is_flagged_rebooted_restored_and_homed(make, tmp_path, kind):
    rig, be = make(f"{kind}=5@3")
    assert be.home().fault is None  # goal writes 1 and 2 (lift, then swing)
    report = be.move_joints(TARGET)  # goal write 3: servo 5 sets its error bit
    assert report.fault is not None and kind in report.fault and not report.converged
    servo = rig.servo(5)
    assert servo.hardware_error == 0 and servo.reboots_received == 1
    assert servo.peek("torque_enable") == 1 and servo.peek("torque_limit") == be.rig.torque_limit_raw
    log_rows = rows(tmp_path)
    assert tuple(log_rows[0]) == COLUMNS
    seq = actions(log_rows)
    assert seq[0] == "detected" and log_rows[0]["kind"] == kind and log_rows[0]["servo_id"] == "5"
    for step in ("reboot", "restore-settings", "home", "verify", "recovered"):
        assert step in seq
    reboot = next(r for r in log_rows if r["action"] == "reboot")
    assert reboot["servo_id"] == "5" and reboot["outcome"] == "no-status"  # docs/sources.md: the first reboot is silent
    assert be.move_joints(TARGET).fault is None  # and the rig works again
    assert [(e.servo_id, e.kind) for e in rig.injector.events] == [(5, kind)]


def fault_rows(log_rows):
    """faults.csv without the per-episode summary rows."""
    return [r for r in log_rows if r["action"] != "episode-summary"]


def unexplained_retries(bus):
    """Retried packets by servo that no late answer explains. Every time-out is either a packet the
    rig never sent (an injected loss) or one that came after it, which the bus counts as late when
    it arrives (or, taken by a retry of the same request, the retry's own answer in its place):
    so this is what the rig injected, however slow the machine was."""
    bus.clear_input()  # a late answer still on its way is counted too
    return dict(bus.stats.retries_by_servo - Counter(bus.stats.late))


@pytest.mark.parametrize("kind, counted", [("drop", "lost"), ("crc", "corrupt")])
def test_a_lost_or_corrupt_status_packet_is_sent_for_again_not_a_fault(make, tmp_path, kind, counted):
    rig, be = make(f"{kind}=3@3")
    be.home()
    report = be.move_joints(TARGET)  # goal write 3: servo 3's next status packet is lost or corrupt
    assert report.fault is None and report.converged
    assert [(e.servo_id, e.kind) for e in rig.injector.events] == [(3, kind)]  # it did happen...
    assert unexplained_retries(be.bus) == {3: 1}  # ...and was retried, once
    late = sum(be.bus.stats.late.values())
    assert dict(+(be.bus.stats.retries - Counter(lost=late))) == {counted: 1}
    assert rig.servo(3).reboots_received == 0 and be.fault_count == 0  # no reboot, no recovery
    assert fault_rows(rows(tmp_path)) == []


def test_a_late_status_packet_is_counted_as_late_not_taken_and_no_fault(make, tmp_path):
    # Servo 3's answer to the step's first poll comes 0.3 s late, inside the bus's late window
    # (0.6 s here; its default is 34 ms after the SDK's 34 ms time-out, for a real bus).
    rig, be = make("late=3@3:0.3", late_window_ms=600.0, packet_retry_budget_s=5.0)
    be.home()
    report = be.move_joints(TARGET)
    assert report.fault is None and report.converged
    assert [(e.servo_id, e.kind) for e in rig.injector.events] == [(3, "late")]
    assert rig.stats.late_packets == 1
    assert unexplained_retries(be.bus) == {}  # a time-out, then its late answer: nothing lost
    assert be.bus.stats.late[3] >= 1 and be.bus.stats.retries_by_servo[3] >= 1
    assert be.health()["packets_late_by_servo"].get("3", 0) >= 1  # summary.json's rig_health shows it
    assert rig.servo(3).reboots_received == 0 and be.fault_count == 0
    assert fault_rows(rows(tmp_path)) == []
    present = [rig.servo(sid).peek("present_position") for sid in be.rig.joint_ids]
    assert list(be.io.fresh_joint_step) == present  # the step's last poll read what the servos hold


def test_a_servo_that_answers_late_again_and_again_is_slow_not_silent(make, tmp_path):
    # Its next four answers come 0.1 s late, inside the late window (0.2 s here): more time-outs than
    # the 3 retries allow, but each late answer shows the servo alive, so none is charged to it and
    # only packet_retry_budget_s bounds them (lost instead, they are a fault: the test below).
    rig, be = make(",".join(["late=3@3:0.1"] * 4), late_window_ms=200.0, packet_retry_budget_s=3.0)
    be.home()
    report = be.move_joints(TARGET)
    assert report.fault is None and report.converged
    assert rig.stats.late_packets == 4 and be.bus.stats.late[3] >= 4
    assert unexplained_retries(be.bus) == {}
    assert rig.servo(3).reboots_received == 0 and be.fault_count == 0 and fault_rows(rows(tmp_path)) == []


def test_a_servo_silent_past_its_retries_is_a_fault_rebooted_and_the_port_reopened(make, tmp_path):
    retries = be_retries = 3
    rig, be = make(",".join(["drop=3@3"] * (retries + 1)), packet_retries=be_retries)  # one loss more than retried
    be.home()
    report = be.move_joints(TARGET)
    assert report.fault is not None and "servo 3" in report.fault
    log_rows = fault_rows(rows(tmp_path))
    assert log_rows[0]["kind"] == "lost" and log_rows[0]["servo_id"] == "3"
    assert "reopen-port" in actions(log_rows) and "reboot" in actions(log_rows, 3)
    assert actions(log_rows)[-1] == "recovered"
    assert rig.servo(3).reboots_received == 1 and unexplained_retries(be.bus) == {3: retries}
    assert be.move_joints(TARGET).fault is None


def test_the_same_losses_with_one_retry_more_are_no_fault(make, tmp_path):
    rig, be = make(",".join(["drop=3@3"] * 4), packet_retries=4)
    be.home()
    assert be.move_joints(TARGET).fault is None and unexplained_retries(be.bus) == {3: 4}
    assert rig.servo(3).reboots_received == 0


def test_connect_rides_through_lost_and_corrupt_packets(tmp_path):
    # every 5th status packet lost or corrupt: connect (pings, model checks, settings written and
    # verified, the Sync Read check) and a step still work, by retrying
    with VirtualRig(faults="seed=2,drop=0.1,crc=0.1") as rig:
        be = DynamixelBackend(port=rig.port, fault_log=tmp_path / "faults.csv", operator=NoOperator(), **FAST)
        try:
            assert be.connected and be.joint_read == "sync"
            assert be.bus.stats.retries["lost"] > 0 and be.bus.stats.retries["corrupt"] > 0
            assert be.fault_count == 0
        finally:
            be.close()


def test_a_vanished_servo_takes_several_attempts(make, tmp_path):
    rig, be = make("vanish=4@3:1.5", boot_timeout_s=0.25)  # longer than one attempt (retries included)
    be.home()
    report = be.move_joints(TARGET)
    assert report.fault is not None
    log_rows = rows(tmp_path)
    failed = [r for r in log_rows if r["action"] == "attempt-failed"]
    assert failed, "the first attempt must fail while the servo is gone"
    recovered = [r for r in log_rows if r["action"] == "recovered"]
    assert len(recovered) == 1 and int(recovered[0]["attempt"]) >= 2
    assert any(r["action"] == "detected" and r["kind"] == "silent" and r["servo_id"] == "4" for r in log_rows)
    assert be.move_joints(TARGET).fault is None


def test_recovery_that_keeps_failing_without_a_terminal_stops_the_run(make, tmp_path):
    rig, be = make("vanish=6@3:30", boot_timeout_s=0.05, max_recovery_attempts=2)
    be.home()
    with pytest.raises(RigUnavailableError, match="No terminal"):
        be.move_joints(TARGET)
    log_rows = rows(tmp_path)
    assert len([r for r in log_rows if r["action"] == "attempt-failed"]) == 2
    assert log_rows[-1]["action"] == "given-up" and log_rows[-1]["outcome"] == "no-operator"


def test_manual_mode_quit_and_reboot(make, tmp_path):
    rig, be = make("vanish=6@3:30,vanish=2@5:0.5", boot_timeout_s=0.05, max_recovery_attempts=1,
                   operator=ScriptedOperator(["home", "quit"]))
    be.home()
    with pytest.raises(RigUnavailableError, match="operator quit"):
        be.move_joints(TARGET)  # servo 6 is gone for good: home fails, then the operator quits
    assert len(be.operator.asked) == 2
    ops = [r["outcome"] for r in rows(tmp_path) if r["action"] == "operator"]
    assert ops == ["home", "quit"]


class WaitThenReboot:
    """An operator who fixes the cable (waits), then asks for a reboot."""

    def __init__(self, wait_s):
        self.wait_s, self.asked = wait_s, 0

    def available(self):
        return True

    def choose(self, summary, timeout_s):
        self.asked += 1
        time.sleep(self.wait_s)
        return "reboot"


def test_manual_reboot_brings_the_rig_back(make, tmp_path):
    rig, be = make("vanish=2@3:1.0", boot_timeout_s=0.05, max_recovery_attempts=1, operator=WaitThenReboot(1.0))
    be.home()
    report = be.move_joints(TARGET)
    assert report.fault is not None and be.operator.asked == 1
    assert be.move_joints(TARGET).fault is None
    assert [r["outcome"] for r in rows(tmp_path) if r["action"] == "operator"] == ["reboot"]


def test_faults_during_reset_and_homing_are_recovered_inside_the_backend(make, tmp_path):
    silent = ",".join(["drop=10@1"] * 4)  # the valve's next 4 status packets: past its 3 retries
    rig, be = make(silent)
    be.home()  # goal write 1 arms the drops of the valve's next status packets
    reading = be.reset_valve(120.0)  # ... which hit the valve reset: recovered and retried
    assert angular_distance_deg(reading, 120.0) <= be.rig.valve_reset_tolerance_deg
    log_rows = rows(tmp_path)
    assert (log_rows[0]["servo_id"], log_rows[0]["kind"], log_rows[0]["action"]) == ("10", "lost", "detected")
    assert actions(log_rows).count("recovered") == 1

    rig2, be2 = make(",".join(["drop=8@1"] * 4))
    report = be2.home()  # servo 8 stays silent in the first poll: recovered, homed again
    assert report.fault is None and report.converged
    assert rig2.injector.events[0].servo_id == 8
    assert be2.recovery_count == 1


def test_a_fault_on_the_homing_of_close_is_logged_and_recovered_before_the_rig_is_relaxed(make, tmp_path):
    """close() homes before the torque goes off: one more goal write, on which a servo may fault
    like on any other. It was a log line only, so faults.csv (and the run's record) missed a fault
    the rig had (tests/test_hw_e2e_train.py's random overloads: one in four runs)."""
    rig, be = make("overload=5@3")
    assert be.home().fault is None  # goal writes 1 and 2
    be.close()  # goal write 3: the homing of close; servo 5 sets its error bit
    assert [e.kind for e in rig.injector.events] == ["overload"]
    log_rows = rows(tmp_path)
    firsts = [r for r in log_rows if r["action"] == "detected" and r["attempt"] == "0"]
    assert [(r["servo_id"], r["kind"]) for r in firsts] == [("5", "overload")]
    assert actions(log_rows).count("recovered") == 1
    servo = rig.servo(5)
    assert servo.hardware_error == 0 and servo.reboots_received == 1
    assert all(s.peek("torque_enable") == 0 for s in rig.servos if s.servo_id in be.rig.joint_ids)  # relaxed
    assert be.fault_count == 1 and be.recovery_count == 1  # summary.json's rig_health counts it


def test_encoder_delay_makes_the_reading_lag_the_valve(make):
    rig, be = make("encoder-delay=0.5")
    be.home()
    true_angle = lambda: rig.world.valve_step() * 360.0 / 4096  # noqa: E731
    be.io.set_valve_torque(True)
    be.io.write_valve_goal_deg(180.0)
    reading = be.read_valve_deg()  # one poll later: the encoder still shows the old angle
    assert angular_distance_deg(reading, true_angle()) > 10.0
    be.io.set_valve_torque(False)
    assert angular_distance_deg(be.reset_valve(90.0), 90.0) <= be.rig.valve_reset_tolerance_deg


def test_fault_log_rows_are_whole_lines_even_when_written_from_threads(tmp_path):
    from hardware.fault_log import FaultLog

    log = FaultLog(tmp_path)
    threads = [threading.Thread(target=lambda i=i: [log.append(i, "lost", "detected", 0, "fault", "x" * 50) for _ in range(50)])
               for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.close()
    got = read_fault_log(tmp_path)
    assert len(got) == 200 and all(r["detail"] == "x" * 50 and r["kind"] == "lost" for r in got)


def test_a_hardware_error_latched_before_connect_is_rebooted_away_at_connect(tmp_path):
    # a run killed between an overload and its recovery leaves the servo's error latched: connect
    # reboots it once (logged as attempt "connect") instead of refusing with "check its power"
    with VirtualRig() as rig:
        rig.servo(4).raise_hardware_error("overload")
        be = DynamixelBackend(port=rig.port, fault_log=tmp_path / "faults.csv", operator=NoOperator(), **FAST)
        try:
            assert be.connected
            servo = rig.servo(4)
            assert servo.hardware_error == 0 and servo.reboots_received == 1
            assert servo.peek("torque_enable") == 1 and servo.peek("torque_limit") == be.rig.torque_limit_raw
            assert all(rig.servo(sid).reboots_received == 0 for sid in be.rig.joint_ids if sid != 4)
            log_rows = [r for r in rows(tmp_path) if r["action"] != "episode-summary"]
            assert [(r["servo_id"], r["action"], r["attempt"]) for r in log_rows] == [
                ("4", "detected", "connect"), ("4", "reboot", "connect"), ("", "wait-boot", "connect"),
                ("4", "recovered", "connect")]
            assert log_rows[0]["kind"] == "overload"
            assert be.move_joints(TARGET).fault is None
        finally:
            be.close()


class _AlwaysOverloaded:
    """A bus on which servo 4 answers every write with its Alert bit, reboots or not."""

    def __init__(self):
        self.reboots = []

    def write(self, sid, key, value):
        if sid == 4:
            raise HardwareErrorFault(f"write {key}: servo 4 reports overload", "overload", 4, 1)

    def write_verified(self, sid, key, value):
        self.write(sid, key, value)

    def read(self, sid, key, **_):
        return 0

    def reboot(self, sid):
        self.reboots.append(sid)
        return True

    def try_ping(self, sid, retries=None):
        return 350


def test_a_hardware_error_that_outlives_the_reboot_at_connect_is_named(tmp_path):
    bus, events = _AlwaysOverloaded(), RigEvents(tmp_path / "faults.csv")
    rig = DynamixelRig(bus, {4: XL320}, RigConfig(), BusConfig(port="/dev/null", boot_grace_s=0.0), io=None,
                       events=events)
    rig.configure_at_connect(1)  # a servo with no error: configured, not rebooted
    with pytest.raises(RigUnavailableError, match=r"servo 4 \(.*\) reports overload at connect and again after a reboot"):
        rig.configure_at_connect(4)
    events.close()
    assert bus.reboots == [4]
    assert [r["action"] for r in rows(tmp_path)] == ["detected", "reboot", "wait-boot", "given-up"]
