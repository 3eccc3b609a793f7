"""`Recovery`: what the rig does after a fault, stage by stage, then the operator.

A fault (a servo silent past the retries, a hardware-error Alert bit, a failing serial port) is
logged as detected, then up to `max_recovery_attempts` (5) automatic attempts run, each these
stages in order (`attempt`):

1. reopen the port, if it failed (wait up to `port_reopen_timeout_s` for the device to come back);
2. let late status packets arrive and drop them;
3. scan: which servos are silent, which report a hardware error;
4. reboot the affected servos ~0.5 s apart;
5. reopen the port after a communication fault (`reopen_port_on_comm_fault`);
6. wait until the rebooted servos answer, restore their settings;
7. home (a move that raises on a fault rather than recover it);
8. verify: every servo answers, no error bit.

An attempt that faults is logged as failed and the next one starts. When all have failed, manual
mode (hardware.operator): an operator picks continue / reboot / home / quit, with a timeout;
without a terminal `RigUnavailableError` is raised. Every stage goes to faults.csv.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from hardware.bus import BusFault, CommFault, HardwareErrorFault
from hardware.config import BusConfig
from hardware.dynamixel_rig import DynamixelRig
from hardware.health import BusHealth, RigEvents
from hardware.operator import Operator
from twin.backend import BackendFault, RigUnavailableError, StepReport

COMM_KINDS = ("lost", "corrupt", "port", "silent")
BUS_SETTLE_S = 0.01  # for late status packets of a failed transaction


def fault_kind(fault: BaseException) -> str:
    return getattr(fault, "kind", None) or "backend"


def _what_to_check(servo_id: int | None, named: Sequence[int]) -> str:
    """The operator's first check, naming the servo(s) at fault: the fault's own, else those the
    failed attempts named, else the whole rig (a port or bus failure names no servo)."""
    ids = [servo_id] if servo_id is not None else sorted(set(named))
    if not ids:
        return "check the rig's power, the U2D2 and the bus cables (no servo was named)"
    which = f"servo {ids[0]}" if len(ids) == 1 else "servos " + ", ".join(map(str, ids))
    return f"check the power and cables of {which}"


class Recovery:
    """Brings the rig back after a fault, or raises RigUnavailableError.

    `home` moves to the home pose and raises a BackendFault on a fault (it must not recover).
    """

    def __init__(self, rig: DynamixelRig, config: BusConfig, health: BusHealth, events: RigEvents,
                 operator: Operator, home: Callable[[], StepReport], step_timeout_s: Callable[[], float]) -> None:
        self.rig, self.config, self.health, self.events = rig, config, health, events
        self.operator, self.home, self.step_timeout_s = operator, home, step_timeout_s

    def recover(self, fault: BackendFault) -> None:
        """Nothing inside recovers again: its stages raise their faults, and `home` is a move that
        raises, so a fault fails the attempt it happens in."""
        self.rig.io.invalidate()
        self.health.faults += 1
        kind, sid = fault_kind(fault), getattr(fault, "servo_id", None)
        self.events(sid, kind, "detected", 0, "fault", str(fault))
        named: list[int] = []  # the servos the failed attempts named, for the operator's message
        try:
            for attempt in range(1, self.config.max_recovery_attempts + 1):
                try:
                    self.attempt(fault, attempt)
                except BackendFault as failure:
                    failed_sid = getattr(failure, "servo_id", None)
                    if failed_sid is not None:
                        named.append(int(failed_sid))
                    self.events(failed_sid, fault_kind(failure), "attempt-failed", attempt, "failed", str(failure))
                    continue
                self.health.recoveries += 1
                self.events(sid, kind, "recovered", attempt, "ok")
                return
            self.manual(fault, named)
        finally:
            self.rig.io.invalidate()

    def attempt(self, fault: BackendFault, attempt: int | str) -> None:
        """One automatic attempt: the stages of the module docstring, in order."""
        rig, bus = self.rig, self.rig.bus
        kind, fault_sid = fault_kind(fault), getattr(fault, "servo_id", None)
        comm = isinstance(fault, CommFault) or kind in COMM_KINDS
        reopened = kind == "port" or not bus.is_open
        if reopened:  # 1
            rig.reopen_port(kind, attempt)
            fault_sid = None  # the port failed, not the servo: the scan says which servos need a reboot
        time.sleep(BUS_SETTLE_S)  # 2
        bus.clear_input()  # no ping mistakes a late packet for its answer
        silent, errors = rig.scan()  # 3
        affected = set(silent) | set(errors)
        if fault_sid is not None and (comm or isinstance(fault, HardwareErrorFault)):
            affected.add(fault_sid)
        for sid in silent:
            self.events(sid, "silent", "detected", attempt, "no answer to ping")
        for sid, status in errors.items():
            kinds = "+".join(rig.tables[sid].decode_errors(status))
            self.events(sid, kinds, "detected", attempt, f"hardware error status 0x{status:02x}")
        rig.reboot(sorted(affected), kind, attempt)  # 4
        if comm and not reopened and self.config.reopen_port_on_comm_fault:  # 5
            rig.reopen_port(kind, attempt)
        if affected:  # 6
            rig.wait_boot(sorted(affected), kind, attempt)
            rig.restore(sorted(affected), kind, attempt)
        report = self.home()  # 7
        if not report.converged:
            raise BusFault(f"homing did not reach the home pose within {self.step_timeout_s()} s", "home-timeout")
        self.events(None, kind, "home", attempt, "ok", f"{report.duration_s:.2f} s")
        silent, errors = rig.scan()  # 8
        if silent or errors:
            raise BusFault(f"after recovery: silent {silent}, hardware errors {errors}", "verify",
                           (silent or list(errors))[0])
        self.events(None, kind, "verify", attempt, "ok")

    def manual(self, fault: BackendFault, named: Sequence[int] = ()) -> None:
        """The operator's turn, until continue, a reboot or home that works, or quit. `named`: the
        servos the failed automatic attempts named (the fault itself may name none)."""
        kind, sid = fault_kind(fault), getattr(fault, "servo_id", None)
        summary = f"{self.config.max_recovery_attempts} automatic recovery attempt(s) failed after: {fault}"
        op = self.operator
        if not op.available():
            self.events(sid, kind, "given-up", "manual", "no-operator", summary)
            raise RigUnavailableError(
                f"{summary}. No terminal to ask an operator (manual mode needs one): {_what_to_check(sid, named)}, "
                "run `gripper-twin rig-check`, then resume."
            ) from fault
        while True:
            self.events(sid, kind, "manual", "manual", "asking", summary)
            choice = op.choose(summary, self.config.manual_timeout_s)
            self.events(sid, kind, "operator", "manual", choice or "no-answer")
            if choice in (None, "quit"):
                raise RigUnavailableError(f"the operator {'quit' if choice else 'did not answer'} after: {fault}") from fault
            if choice == "continue":
                return
            try:
                if choice == "reboot":
                    self.attempt(fault, "manual")
                    return
                if self.home().converged:
                    self.events(None, kind, "home", "manual", "ok")
                    return
                self.events(None, kind, "home", "manual", "failed", "did not converge")
            except BackendFault as failure:
                self.events(getattr(failure, "servo_id", None), fault_kind(failure), "attempt-failed", "manual",
                            "failed", str(failure))
                summary = f"manual {choice} failed: {failure}"
