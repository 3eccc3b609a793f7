"""`DynamixelRig`: the rig's servos on the bus, and what is done to them outside a step.

Connect: open the port (an exclusive lock: hardware.bus), ping every ID and check its model (a
missing or wrong servo is a `RigConnectionError` naming the ID, what answered and what to check),
then per joint: torque off, the rig's joint limits into the angle-limit registers (a second line of
defence behind the clamping), Torque Limit and Moving Speed from RigConfig, one LED colour per
finger, torque on. The XL330 keeps its torque off (the valve turns freely) in Position Control
mode. Then the joints' Sync Read is checked against per-servo READs, with READs as the fallback.

The rest are the stages recovery is made of (hardware.recovery): scan which servos are silent or
report an error, reboot them, reopen a vanished port, wait for rebooted servos, restore their
settings; and relaxing the joints when the rig is let go.
"""

from __future__ import annotations

import logging
import time

from hardware.bus import BusFault, CommFault, DynamixelBus, HardwareErrorFault, RigConnectionError
from hardware.config import BusConfig
from hardware.control_table import ControlTable, model_name
from hardware.health import RigEvents
from hardware.rig_io import DynamixelIO
from twin.rig import JOINT_NAMES, JOINTS_PER_FINGER, RigConfig
from twin.units import XL320_JOINT_MODE

log = logging.getLogger("hardware.backend")

POSITION_MODE = 3  # XL330 Operating Mode(11): position control within one turn
PORT_POLL_S = 0.1  # while waiting for a vanished serial device to come back
BOOT_POLL_S = 0.02  # while waiting for rebooted servos to answer


class DynamixelRig:
    """The servos of one rig over `bus`: their IDs, models and settings."""

    def __init__(self, bus: DynamixelBus, tables: dict[int, ControlTable], rig: RigConfig, config: BusConfig,
                 io: DynamixelIO, events: RigEvents) -> None:
        self.bus, self.tables, self.rig, self.config, self.io, self.events = bus, tables, rig, config, io, events

    def role(self, servo_id: int) -> str:
        if servo_id == self.rig.valve_id:
            return "valve encoder"
        return JOINT_NAMES[self.rig.joint_ids.index(servo_id)]

    @property
    def all_ids(self) -> tuple[int, ...]:
        return tuple(self.rig.joint_ids) + (self.rig.valve_id,)

    # --- connect --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the bus, check every servo, configure them. RigConnectionError on any problem."""
        self.bus.open()
        try:
            self.check_servos()
            for sid in self.all_ids:
                self.configure_at_connect(sid)
            self.choose_joint_read()
        except BusFault as fault:
            self.bus.close()
            raise RigConnectionError(
                f"setting up servo {fault.servo_id} ({self.role(fault.servo_id) if fault.servo_id else 'bus'}) "
                f"failed: {fault}. Check its power and cable, then run `gripper-twin rig-check --port {self.config.port}`."
            ) from fault
        except RigConnectionError:
            self.bus.close()
            raise

    def check_servos(self) -> None:
        answered: dict[int, int] = {}
        problems: list[str] = []
        for sid in self.all_ids:
            expected = self.tables[sid]
            model = self.bus.try_ping(sid)
            if model is None:
                problems.append(f"ID {sid} ({self.role(sid)}, {expected.model_name}) did not answer a ping")
                continue
            answered[sid] = model
            if model != expected.model_number:
                problems.append(
                    f"ID {sid} ({self.role(sid)}) answered as {model_name(model)} (model {model}), "
                    f"expected {expected.model_name} (model {expected.model_number}): is the ID set right?"
                )
        if not problems:
            return
        cfg = self.config
        heard = ", ".join(f"{sid}={model_name(m)}" for sid, m in sorted(answered.items())) or "nothing at all"
        hint = (
            "check the U2D2's USB cable, the OpenCM 485 board's power (7.7 V) and the baud rate"
            if not answered
            else "check that finger's daisy chain (cable, connector) and power, and the servo's ID and "
            "baud rate (Dynamixel Wizard)"
        )
        raise RigConnectionError(
            f"the rig on {cfg.port} at {cfg.baudrate} baud is not as configured: "
            + "; ".join(problems)
            + f". Answered: {heard}. What to check: {hint}."
        )

    def configure_at_connect(self, sid: int) -> None:
        """`configure`, rebooting the servo once if it reports a latched hardware error.

        A hardware error (overload, overheat, voltage) stays latched until a reboot, and the servo
        answers every instruction with its Alert bit set, so no setting can be written: a rig left
        overloaded, or a run killed between an overload and its recovery, would never connect
        again. The reboot and the wait are recovery's stages (`reboot`, `wait_boot`), logged to
        faults.csv as attempt "connect"; a servo whose error is back after it is a
        RigConnectionError naming the error. A servo with no error sees the same traffic as before."""
        try:
            self.configure(sid)
            return
        except HardwareErrorFault as fault:
            kind = fault.kind
            self.events(sid, kind, "detected", "connect", "fault", str(fault))
        self.reboot([sid], kind, "connect")
        self.wait_boot([sid], kind, "connect")
        try:
            self.configure(sid)
        except HardwareErrorFault as again:
            self.events(sid, kind, "given-up", "connect", "failed", str(again))
            raise RigConnectionError(
                f"servo {sid} ({self.role(sid)}) reports {again.kind} at connect and again after a reboot "
                f"({again}). Take the load off that finger, let the servo cool and check its supply voltage, "
                f"then run `gripper-twin rig-check --port {self.config.port}`."
            ) from again
        self.events(sid, kind, "recovered", "connect", "ok", "rebooted at connect")

    def configure(self, sid: int) -> None:
        """Settings the servo needs (written at connect and again after a reboot)."""
        bus, r, cfg = self.bus, self.rig, self.config
        bus.write(sid, "torque_enable", 0)
        if cfg.return_delay_time_raw is not None:
            self._write_eeprom(sid, "return_delay_time", cfg.return_delay_time_raw)
        if sid == r.valve_id:
            self._write_eeprom(sid, "operating_mode", POSITION_MODE)
            bus.write_verified(sid, "led", cfg.valve_led)
            return  # torque stays off: the valve turns freely under the fingers
        j = r.joint_ids.index(sid)
        # Joint mode (a rig last driven in wheel mode, as the lab's velocity code left it, would
        # ignore every goal position); twin.control says why velocity control stays in it.
        self._write_eeprom(sid, "operating_mode", XL320_JOINT_MODE)
        if cfg.write_angle_limits:
            self._write_eeprom(sid, "min_position_limit", r.joint_min_step[j])
            self._write_eeprom(sid, "max_position_limit", r.joint_max_step[j])
        bus.write_verified(sid, "torque_limit", r.torque_limit_raw)
        bus.write_verified(sid, "moving_speed", r.speed_limit_raw)
        bus.write_verified(sid, "led", cfg.finger_leds[j // JOINTS_PER_FINGER])
        bus.write_verified(sid, "torque_enable", 1)

    def _write_eeprom(self, sid: int, key: str, value: int) -> None:
        if self.bus.read(sid, key) != value:  # EEPROM wears: write only what differs
            self.bus.write_verified(sid, key, value)

    def choose_joint_read(self) -> None:
        """Check the Sync Read against per-servo READs once; fall back to READs if it fails."""
        if self.io.joint_read != "sync" or not self.config.verify_sync_read:
            return
        ids = tuple(self.rig.joint_ids)
        single = self.bus.read_many("present_position", ids)
        try:
            synced = self.bus.sync_read("present_position", ids)
        except CommFault as fault:
            log.warning("Sync Read of the joints failed (%s); reading each servo instead", fault)
            self.io.joint_read = "single"
            return
        tol = self.rig.goal_tolerance_step
        off = {sid: (synced[sid], single[sid]) for sid in ids if abs(synced[sid] - single[sid]) > tol}
        if off:
            log.warning("Sync Read disagrees with READ for %s; reading each servo instead", off)
            self.io.joint_read = "single"

    # --- what recovery is made of ---------------------------------------------------------------
    def scan(self) -> tuple[list[int], dict[int, int]]:
        """Which servos do not answer, and which report a hardware error (ID -> status)."""
        silent: list[int] = []
        errors: dict[int, int] = {}
        for sid in self.all_ids:
            if self.bus.try_ping(sid) is None:
                silent.append(sid)
                continue
            try:
                status = self.bus.read(sid, "hardware_error_status", alert_ok=True)
            except CommFault:
                silent.append(sid)
                continue
            if status:
                errors[sid] = status
        return silent, errors

    def reboot(self, ids: list[int], kind: str, attempt: int | str) -> None:
        """Protocol 2.0 REBOOT, `reboot_interval_s` apart (a reboot without status is no failure: the
        first can report a communication error although the servo rebooted)."""
        for n, sid in enumerate(ids):
            if n:
                time.sleep(self.config.reboot_interval_s)
            acked = self.bus.reboot(sid)
            self.events(sid, kind, "reboot", attempt, "ack" if acked else "no-status")

    def reopen_port(self, kind: str, attempt: int | str) -> None:
        """(Re)open the port, waiting up to `port_reopen_timeout_s` for the device to come back
        (a USB cable plugged in again, a restarted adapter). CommFault("port") if it does not."""
        self.bus.close()
        deadline = time.monotonic() + self.config.port_reopen_timeout_s
        t0 = time.monotonic()
        while True:
            try:
                self.bus.open()
                break
            except RigConnectionError as exc:
                if time.monotonic() >= deadline:
                    self.events(None, "port", "reopen-port", attempt, "failed", str(exc))
                    raise CommFault(f"the port did not come back within {self.config.port_reopen_timeout_s} s: {exc}",
                                    "port") from exc
                time.sleep(PORT_POLL_S)
        self.events(None, kind, "reopen-port", attempt, "ok", f"{time.monotonic() - t0:.2f} s")

    def wait_boot(self, ids: list[int], kind: str, attempt: int | str) -> None:
        """Until every rebooted servo answers a ping again (CommFault after `boot_timeout_s`)."""
        cfg = self.config
        deadline = time.monotonic() + cfg.boot_timeout_s
        waiting = list(ids)
        t0 = time.monotonic()
        while waiting:
            waiting = [sid for sid in waiting if self.bus.try_ping(sid, retries=0) is None]
            if not waiting:
                break
            if time.monotonic() >= deadline:
                self.events(waiting[0], "silent", "wait-boot", attempt, "failed",
                            f"no answer after {cfg.boot_timeout_s} s: {waiting}")
                raise CommFault(f"servo(s) {waiting} did not answer within {cfg.boot_timeout_s} s of a reboot",
                                "silent", waiting[0])
            time.sleep(BOOT_POLL_S)
        time.sleep(cfg.boot_grace_s)
        self.events(None, kind, "wait-boot", attempt, "ok", f"{time.monotonic() - t0:.2f} s")

    def restore(self, ids: list[int], kind: str, attempt: int | str) -> None:
        for sid in ids:
            self.configure(sid)
        self.events(None, kind, "restore-settings", attempt, "ok", f"servos {ids}")

    def relax_joints(self) -> None:
        """Every joint's torque off: the servos stop holding and heating; the gearbox keeps the pose."""
        for sid in self.rig.joint_ids:
            self.bus.write(sid, "torque_enable", 0)
