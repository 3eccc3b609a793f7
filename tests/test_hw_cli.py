"""rig-check and virtual-rig as commands; the rig's life cycle leaves no threads or fds behind."""

import os
import threading
import time

import numpy as np
import pytest

from hardware.backend import DynamixelBackend
from hardware.commands import main as hw_main
from hardware.config import BusConfig
from hardware.operator import NoOperator
from hardware.rigcheck import check_rig, format_rows
from hardware.virtual.process import RigProcess, RigProcessError
from hardware.virtual.rig import VirtualRig
from twin.rig import RigConfig


def open_fds():
    return set(os.listdir("/proc/self/fd"))


def test_start_stop_leaves_no_thread_or_fd_behind():
    fds, threads = open_fds(), threading.active_count()
    for _ in range(3):
        with VirtualRig() as rig:
            be = DynamixelBackend(port=rig.port, operator=NoOperator())
            be.home()
            be.close()
    assert threading.active_count() == threads
    assert open_fds() == fds


def test_rig_check_rows_on_a_healthy_rig():
    with VirtualRig() as rig:
        rows = check_rig(BusConfig(port=rig.port))
    assert [r.servo_id for r in rows] == list(range(1, 11))
    assert all(r.ok for r in rows), format_rows(rows)
    assert rows[0].model == "XL-320" and rows[9].model == "XL330-M077-T"
    assert rows[0].firmware is not None and rows[0].voltage_v == pytest.approx(7.7)
    assert rows[0].inside_limits is True and rows[9].inside_limits is None
    text = format_rows(rows)
    assert "finger2_middle" in text and "valve encoder" in text


def test_rig_check_reports_errors_missing_and_out_of_limit_servos(capsys):
    with VirtualRig(rig=RigConfig(valve_id=11)) as rig:  # nothing on ID 10
        rig.servo(4).raise_hardware_error("overload")
        wide = RigConfig(joint_min_step=(100, 300, 130, 100, 198, 152, 100, 250, 140),
                         home_step=(512, 300, 750, 512, 250, 750, 512, 250, 750))  # ID 2 sags below 300
        rows = {r.servo_id: r for r in check_rig(BusConfig(port=rig.port), wide)}
        assert "no answer" in rows[10].problem
        assert "overload" in rows[4].problem and rows[4].hardware_error == "overload"
        assert rows[2].inside_limits is False and "outside limits" in rows[2].problem
        assert rows[1].ok
        code = hw_main(["rig-check", "--port", rig.port])
    assert code == 1
    out = capsys.readouterr()
    assert "ID 10" in out.err and "overload" in out.out


def test_rig_check_exit_codes(capsys):
    with VirtualRig() as rig:
        assert hw_main(["rig-check", "--port", rig.port]) == 0
    assert "all 10 servos ready" in capsys.readouterr().out
    assert hw_main(["rig-check", "--port", "/dev/no-such-u2d2"]) == 2
    assert "cannot open the servo bus" in capsys.readouterr().err


def test_bad_fault_spec_is_one_clean_line(capsys):
    assert hw_main(["virtual-rig", "--faults", "drop=7"]) == 2
    err = capsys.readouterr().err
    assert "bad fault spec item 'drop=7'" in err and "Traceback" not in err


@pytest.mark.parametrize("port", ["-1", "70000", "x"])
def test_virtual_rig_touch_port_out_of_range_is_one_line(capsys, port):
    with pytest.raises(SystemExit) as stop:
        hw_main(["virtual-rig", "--touch-port", port])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--touch-port: expected a port number 0-65535" in err and "Traceback" not in err


def test_virtual_rig_touch_port_in_use_is_one_line_before_the_rig_serves(capsys):
    import socket

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        assert hw_main(["virtual-rig", "--touch-port", str(taken), "--duration", "5"]) == 2
    out, err = capsys.readouterr()
    assert f"--touch-port {taken}: cannot listen on 127.0.0.1:{taken}" in err and "choose another port" in err
    assert "Traceback" not in err and out == ""  # no device path printed: nothing was served


def test_virtual_rig_command_in_a_subprocess_serves_the_backend():
    rig = RigProcess.start(["--faults", "seed=1,overload=3@3"])  # home is 2 goal writes (lift, swing)
    log_path = rig.log_path
    try:
        be = DynamixelBackend(port=rig.port, operator=NoOperator(), reboot_interval_s=0.01, boot_grace_s=0.01)
        assert be.home().fault is None
        report = be.move_joints(np.zeros(9))
        assert report.fault is not None and "overload" in report.fault
        assert be.move_joints(np.zeros(9)).fault is None
        be.close()
    finally:
        code = rig.stop(timeout_s=10)
    assert code == 0, rig.log_text()
    assert "fault overload on servo 3 at goal write 3" in rig.log_text()  # reported at SIGTERM, into a file
    assert not log_path.exists()  # its temporary log, read and removed


def test_a_virtual_rig_process_that_cannot_start_says_why(tmp_path):
    with pytest.raises(RigProcessError, match=r"printed no device path.*drop=7"):
        RigProcess.start(["--faults", "drop=7"], log_path=tmp_path / "rig.log")
    assert "drop=7" in (tmp_path / "rig.log").read_text()  # the log a caller asked for stays


def test_terminal_operator_reads_a_choice_from_a_tty_and_times_out():
    import io
    import pty

    from hardware.operator import TerminalOperator, parse_choice

    master, slave = pty.openpty()
    try:
        with open(slave, "r", closefd=False) as tty_in:
            out = io.StringIO()
            op = TerminalOperator(stdin=tty_in, stdout=out)
            assert op.available()
            os.write(master, b"bogus\nr\n")
            assert op.choose("servo 5 overload", timeout_s=2.0) == "reboot"
            assert "servo 5 overload" in out.getvalue() and "'bogus' is not one of" in out.getvalue()
            t0 = time.monotonic()
            assert op.choose("again", timeout_s=0.2) is None  # nobody answers: quit
            assert time.monotonic() - t0 < 2.0
    finally:
        os.close(master)
        os.close(slave)
    assert not TerminalOperator(stdin=io.StringIO()).available()
    assert parse_choice("Q") == "quit" and parse_choice("cont") == "continue" and parse_choice("x") is None
