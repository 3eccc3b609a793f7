"""The real backend: the rig's 9 XL-320s and the XL330 valve encoder over `dynamixel_sdk`.

    backend = DynamixelBackend(port="/dev/ttyUSB0")        # or twin.make_env(..., backend="real")

Connect: open the port, ping every ID and check its model (a missing or wrong servo is a
`RigConnectionError` naming the ID, what answered and what to check), then per joint: torque off,
the rig's joint limits into CW/CCW Angle Limit (a second line of defence behind the clamping),
Torque Limit and Moving Speed from RigConfig, one LED colour per finger, torque on. The XL330 keeps
its torque off (the valve turns freely) in Position Control mode (goals are absolute within a
turn: a reset from 359 to 1 deg goes the long way round, as on the rig).

A step (twin.backend.ServoBackend): the 9 goals, clamped to the joint limits whatever the caller
asks, go out in ONE Sync Write; the positions come back by Sync Read (ROBOTIS's DynamixelSDK
sync_read_write example lists the XL-320; the lab's code used Bulk transfers, docs/sources.md),
checked at connect against per-servo READs (falling back to those if the Sync Read disagrees or
is not answered). The poll repeats until every joint is within 10 steps of its goal or the task
definition's step rule ends it (twin.task_def.StepRule, shared with the twin: the lab's 5 s of
wall time; "strict" adds a stall rule). Then the valve encoder is read, so
a step's bus traffic is Sync Write + Sync Read(s) + one READ, and the observation that follows
comes from those reads without touching the bus again.

A lost or corrupt status packet is retried inside its transaction (hardware.bus), at connect as
in a step; a step whose packets were retried but whose servos all answered is an ordinary step.
Each episode gets one "episode-summary" row in faults.csv with its counts of retried packets.

Faults (a servo silent past the retries, a hardware-error Alert bit, a failing serial port)
start the automatic recovery, up to `max_recovery_attempts` (5) times: after a port failure wait
for the device to come back and reopen it (`port_reopen_timeout_s` per attempt); reboot the
affected servos ~0.5 s apart (Protocol 2.0 REBOOT; a reboot without status is not taken as a
failure: the first reboot can report a communication error although the servo rebooted), reopen
the port after a communication fault, wait until the rebooted servos answer again, restore their
settings, home, verify (every servo answers, no error bit). Then manual mode (hardware.operator):
an operator on a terminal picks continue / reboot / home / quit with a timeout; without a
terminal `RigUnavailableError` is raised. Every fault and recovery action goes to faults.csv
(hardware.fault_log). A fault during a step ends it with `StepReport.fault` set; faults during
home() and reset_valve() are recovered and retried inside the backend.

close() homes the fingers and turns every joint's torque off (`relax_on_close`), closes the port
and is idempotent; after it every call raises `BackendClosedError` rather than reopen the port
and move the gripper.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hardware.bus import PORT_ERRORS, BusFault, CommFault, DynamixelBus, HardwareErrorFault, RigConnectionError
from hardware.config import DEFAULT_BAUDRATE, DEFAULT_PORT, BusConfig
from hardware.control_table import XL320, XL330_M077, ControlTable, model_name
from hardware.fault_log import FaultLog
from hardware.operator import NoOperator, Operator, TerminalOperator
from twin.backend import BackendClosedError, BackendFault, RigUnavailableError, ServoBackend, StepReport
from twin.rig import JOINT_NAMES, JOINTS_PER_FINGER, RigConfig
from twin.units import (
    xl320_load_to_signed,
    xl320_step_to_deg,
    xl330_deg_to_step,
    xl330_step_to_deg,
)

log = logging.getLogger(__name__)

POSITION_MODE = 3  # XL330 Operating Mode(11): position control within one turn
COMM_KINDS = ("lost", "corrupt", "port", "silent")
BUS_SETTLE_S = 0.01
PORT_POLL_S = 0.1  # while waiting for a vanished serial device to come back


def fault_kind(fault: BaseException) -> str:
    return getattr(fault, "kind", None) or "backend"


class DynamixelBackend(ServoBackend):
    """`twin.backend.ServoBackend` on the real bus (or on the virtual rig's pseudo-terminal)."""

    def __init__(
        self,
        rig: RigConfig | None = None,
        port: str = DEFAULT_PORT,
        baudrate: int = DEFAULT_BAUDRATE,
        **options: Any,
    ) -> None:
        """Options: any `hardware.config.BusConfig` field (max_recovery_attempts, reboot_interval_s,
        boot_timeout_s, manual_timeout_s, finger_leds, verify_writes, joint_read, ...), plus
        `operator` (a hardware.operator.Operator for manual mode; default: the terminal if stdin
        is one, else nobody), `fault_log` (path of faults.csv or a run directory) and
        `connect` (False: do not touch the bus until connect() is called).
        """
        super().__init__(rig)
        if "randomize" in options:
            raise ValueError("randomize (domain randomisation) draws a simulated twin per episode; the real rig "
                             "is as it was built: train on the sim backend with --randomize")
        if "params" in options:
            raise ValueError(
                "params (a parameter overlay) changes the simulated twin; the real rig is as it was built. To stand "
                "in for a rig whose build differs, give the overlay to the virtual rig: "
                "gripper-twin virtual-rig --params FILE"
            )
        operator = options.pop("operator", None)
        fault_log = options.pop("fault_log", None)
        connect = bool(options.pop("connect", True))
        self.config, unknown = BusConfig.from_options(options, port=str(port), baudrate=int(baudrate))
        if unknown:
            valid = sorted(BusConfig.field_names() + ["operator", "fault_log", "connect"])
            raise ValueError(
                f"unknown option(s) for the real backend: {', '.join(sorted(unknown))}; valid: {', '.join(valid)}"
            )
        r = self.rig
        self.tables: dict[int, ControlTable] = {jid: XL320 for jid in r.joint_ids}
        self.tables[r.valve_id] = XL330_M077
        self.bus = DynamixelBus(self.config, self.tables)
        self.operator: Operator = operator if operator is not None else TerminalOperator()
        self.fault_log: FaultLog | None = None
        if fault_log is not None:
            self.set_fault_log(fault_log)
        self.joint_read = self.config.joint_read
        self._fresh_joint_step: NDArray[np.int64] | None = None
        self._fresh_valve_step: int | None = None
        self._in_recovery = False
        self._in_procedure = False
        self.fault_count = 0
        self.recovery_count = 0
        self.connected = False
        self.closed = False
        self.episodes = 0  # begun so far (begin_episode)
        self._episode_mark: tuple[dict, int, int] | None = None  # bus counts, faults, recoveries at its start
        if connect:
            try:
                self.connect()
            except BaseException:
                self.close()
                raise

    # --- names ----------------------------------------------------------------------------------
    def role(self, servo_id: int) -> str:
        if servo_id == self.rig.valve_id:
            return "valve encoder"
        return JOINT_NAMES[self.rig.joint_ids.index(servo_id)]

    @property
    def all_ids(self) -> tuple[int, ...]:
        return tuple(self.rig.joint_ids) + (self.rig.valve_id,)

    # --- connect --------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self.closed:
            raise BackendClosedError(
                f"the real backend on {self.config.port} has been closed; it moves nothing any more. "
                "Make a new environment (twin.make_env(..., backend='real')) to use the rig again."
            )

    def connect(self) -> None:
        """Open the bus, check every servo, configure them. RigConnectionError on any problem."""
        self._check_open()
        self.bus.open()
        try:
            self._check_servos()
            for sid in self.all_ids:
                self._configure(sid)
            self._choose_joint_read()
        except BusFault as fault:
            self.bus.close()
            raise RigConnectionError(
                f"setting up servo {fault.servo_id} ({self.role(fault.servo_id) if fault.servo_id else 'bus'}) "
                f"failed: {fault}. Check its power and cable, then run `gripper-twin rig-check --port {self.config.port}`."
            ) from fault
        except RigConnectionError:
            self.bus.close()
            raise
        self.connected = True
        log.info("rig connected on %s: %d joints + valve encoder", self.config.port, len(self.rig.joint_ids))

    def _check_servos(self) -> None:
        answered: dict[int, int] = {}
        problems: list[str] = []
        for sid in self.all_ids:
            expected = self.tables[sid]
            model = self.bus.try_ping(sid)
            if model is None:
                problems.append(
                    f"ID {sid} ({self.role(sid)}, {expected.model_name}) did not answer a ping"
                )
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

    def _configure(self, sid: int) -> None:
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

    def _choose_joint_read(self) -> None:
        """Check the Sync Read against per-servo READs once; fall back to READs if it fails."""
        if self.joint_read != "sync" or not self.config.verify_sync_read:
            return
        ids = tuple(self.rig.joint_ids)
        single = self.bus.read_many("present_position", ids)
        try:
            synced = self.bus.sync_read("present_position", ids)
        except CommFault as fault:
            log.warning("Sync Read of the joints failed (%s); reading each servo instead", fault)
            self.joint_read = "single"
            return
        off = {sid: (synced[sid], single[sid]) for sid in ids if abs(synced[sid] - single[sid]) > self.rig.goal_tolerance_step}
        if off:
            log.warning("Sync Read disagrees with READ for %s; reading each servo instead", off)
            self.joint_read = "single"

    def begin_step(self) -> None:
        self._invalidate()

    # --- ServoBackend raw hooks -----------------------------------------------------------------
    def _invalidate(self) -> None:
        self._fresh_joint_step = None
        self._fresh_valve_step = None

    def _write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        goal = self.rig.clamp_steps(goal_step)  # clamped here too: nothing outside the limits goes out
        self._invalidate()
        self.bus.sync_write("goal_position", {sid: int(g) for sid, g in zip(self.rig.joint_ids, goal)})

    def _read_joint_steps(self) -> NDArray[np.int64]:
        ids = tuple(self.rig.joint_ids)
        if self.joint_read == "sync":
            values = self.bus.sync_read("present_position", ids)
        else:
            values = self.bus.read_many("present_position", ids)
        steps = np.array([values[sid] for sid in ids], dtype=np.int64)
        self._fresh_joint_step = steps
        return steps

    def _set_valve_torque(self, enabled: bool) -> None:
        self._invalidate()
        self.bus.write(self.rig.valve_id, "torque_enable", int(bool(enabled)))

    def _write_valve_goal_deg(self, angle_deg: float) -> None:
        self._invalidate()
        self.bus.write(self.rig.valve_id, "goal_position", int(xl330_deg_to_step(angle_deg)))

    def _read_valve_step(self) -> int:
        return self.bus.read(self.rig.valve_id, "present_position")

    def _read_joint_loads(self) -> NDArray[np.int64]:
        ids = tuple(self.rig.joint_ids)
        raw = self.bus.sync_read("present_load", ids) if self.joint_read == "sync" else self.bus.read_many("present_load", ids)
        return xl320_load_to_signed([raw[sid] for sid in ids])

    def _now_s(self) -> float:
        return time.monotonic()

    def _wait_s(self, duration_s: float) -> None:
        time.sleep(duration_s)

    # --- the interface ----------------------------------------------------------------------------
    def move_joints(self, targets_deg: ArrayLike) -> StepReport:
        self._check_open()
        report = super().move_joints(targets_deg)
        if report.fault is not None:
            return report
        joints = self._fresh_joint_step
        try:
            valve = self._read_valve_step()
        except BackendFault as fault:
            log.warning("fault reading the valve after a step: %s", fault)
            self._recover(fault)
            return dataclasses.replace(report, converged=False, fault=str(fault))
        self._fresh_joint_step, self._fresh_valve_step = joints, valve
        return report

    def read_joints_deg(self) -> NDArray[np.float64]:
        self._check_open()
        if self._fresh_joint_step is not None:
            return xl320_step_to_deg(self._fresh_joint_step)
        return xl320_step_to_deg(self._guarded(self._read_joint_steps))

    def read_valve_deg(self) -> float:
        self._check_open()
        if self._fresh_valve_step is not None:
            return float(xl330_step_to_deg(self._fresh_valve_step))
        return float(xl330_step_to_deg(self._guarded(self._read_valve_step)))

    def _guarded(self, read: Any) -> Any:
        """A read outside a step: on a fault, recover, then re-raise (the caller retries its reset).

        Inside home()/reset_valve() (or a recovery) the fault goes straight up: those recover it.
        """
        if self._in_procedure or self._in_recovery:
            return read()
        try:
            return read()
        except BackendFault as fault:
            self._recover(fault)
            raise

    def home(self) -> StepReport:
        self._check_open()
        return self._retry("home", lambda: ServoBackend.home(self))

    def reset_valve(self, angle_deg: float) -> float:
        self._check_open()
        return self._retry("valve reset", lambda: ServoBackend.reset_valve(self, angle_deg))

    # --- per-episode bus health -----------------------------------------------------------------
    def begin_episode(self) -> None:
        """Close the previous episode's counts with a summary row, and start counting anew."""
        self._check_open()
        self._summarise_episode()
        self.episodes += 1
        self._episode_mark = (self.bus.stats.snapshot(), self.fault_count, self.recovery_count)

    def _summarise_episode(self) -> None:
        """faults.csv: one "episode-summary" row with the episode's retried packets (a retried
        packet is not an alarm, so it gets a count here rather than a row of its own)."""
        if self._episode_mark is None:
            return
        before, faults0, recoveries0 = self._episode_mark
        self._episode_mark = None
        now = self.bus.stats.snapshot()

        def delta(name: str) -> dict:
            return {k: v - before[name].get(k, 0) for k, v in now[name].items() if v - before[name].get(k, 0)}

        retries, by_servo = delta("retries"), delta("retries_by_servo")
        faults, recoveries = self.fault_count - faults0, self.recovery_count - recoveries0
        detail = (f"packets retried: {sum(retries.values())} ({_counts(retries)}); by servo: {_counts(by_servo)}; "
                  f"transactions: {sum(delta('transactions').values())}; faults: {faults}; recoveries: {recoveries}")
        quiet = not (retries or faults)  # a clean episode is a row in faults.csv, not a line on the console
        self._log(None, "packets", "episode-summary", self.episodes, "faulted" if faults else "ok", detail,
                  level=logging.DEBUG if quiet else logging.INFO)

    def health(self) -> dict[str, Any]:
        stats = self.bus.stats
        return {
            "packets_retried": dict(stats.retries),
            "packets_retried_by_servo": {str(k): v for k, v in sorted(stats.retries_by_servo.items())},
            "packet_errors": dict(stats.faults),
            "transactions": sum(stats.transactions.values()),
            "faults": self.fault_count,
            "recoveries": self.recovery_count,
            "episodes": self.episodes,
        }

    def _retry(self, what: str, fn: Any) -> Any:
        attempts = max(1, self.config.max_recovery_attempts) + 1
        last: BaseException | None = None
        for _ in range(attempts):
            try:
                self._in_procedure = True
                try:
                    out = fn()
                finally:
                    self._in_procedure = False
            except BackendFault as fault:  # raised outside a step's own handler: recover here
                last = fault
                self._recover(fault)
                continue
            if isinstance(out, StepReport) and out.fault is not None:
                last = BackendFault(out.fault)  # the step recovered already; do it again
                continue
            self._invalidate()
            return out
        self._log(None, "backend", "given-up", attempts, "failed", f"{what} kept failing: {last}")
        raise RigUnavailableError(f"{what} failed {attempts} times in a row (last: {last}); the rig needs a look")

    def set_fault_log(self, path: Any) -> None:
        if self.fault_log is not None:
            self.fault_log.close()
        self.fault_log = FaultLog(Path(path))

    def close(self) -> None:
        """Leave the rig safe and let go of it. Idempotent; every later call raises BackendClosedError.

        With `relax_on_close` (the default) a connected rig is first homed (fingers lifted clear of
        the valve), then every joint's torque goes off: the servos stop holding and heating, and
        the gearbox keeps the pose. A rig that faults while doing so is left as it is (logged).
        """
        if self.closed:
            return
        self.closed = True
        try:
            if self.connected and self.bus.is_open and self.config.relax_on_close and not self._in_recovery:
                self._relax()
        finally:
            self._summarise_episode()
            self.bus.close()
            self.connected = False
            if self.fault_log is not None:
                self.fault_log.close()

    def _relax(self) -> None:
        try:
            report = self._move_to_steps_raw(np.asarray(self.rig.home_step, dtype=np.int64))
            for sid in self.rig.joint_ids:
                self.bus.write(sid, "torque_enable", 0)
            log.info("rig left at home with torque off (homed: %s)", report.converged)
        except (BackendFault, *PORT_ERRORS) as exc:
            log.warning("could not home and relax the rig on close (%s); it is left as it is", exc)

    def _move_to_steps_raw(self, goal: NDArray[np.int64]) -> StepReport:
        """A move with no recovery: a fault raises (used on close, where nothing is recovered)."""
        self._in_recovery = True  # _recover re-raises inside a recovery: a fault ends the move
        try:
            report = self._move_to_steps(goal)
        finally:
            self._in_recovery = False
        if report.fault is not None:
            raise BusFault(report.fault, "close")
        return report

    # --- recovery -------------------------------------------------------------------------------
    def _log(self, servo_id: int | None, kind: str, action: str, attempt: int | str = 0, outcome: str = "",
             detail: str = "", level: int = logging.INFO) -> None:
        log.log(level, "rig %s: servo=%s kind=%s attempt=%s %s %s", action, servo_id, kind, attempt, outcome, detail)
        if self.fault_log is not None:
            self.fault_log.append(servo_id, kind, action, attempt, outcome, detail)

    def _recover(self, fault: BackendFault) -> None:
        if self._in_recovery:
            raise fault  # a fault inside the recovery fails that attempt
        self._in_recovery = True
        self._invalidate()
        self.fault_count += 1
        kind, sid = fault_kind(fault), getattr(fault, "servo_id", None)
        self._log(sid, kind, "detected", 0, "fault", str(fault))
        try:
            for attempt in range(1, self.config.max_recovery_attempts + 1):
                try:
                    self._recovery_attempt(fault, attempt)
                except BackendFault as failure:
                    self._log(getattr(failure, "servo_id", None), fault_kind(failure), "attempt-failed", attempt, "failed", str(failure))
                    continue
                self.recovery_count += 1
                self._log(sid, kind, "recovered", attempt, "ok")
                return
            self._manual_mode(fault)
        finally:
            self._in_recovery = False
            self._invalidate()

    def _scan(self) -> tuple[list[int], dict[int, int]]:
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

    def _recovery_attempt(self, fault: BackendFault, attempt: int | str) -> None:
        kind, fault_sid = fault_kind(fault), getattr(fault, "servo_id", None)
        comm = isinstance(fault, CommFault) or kind in COMM_KINDS
        reopened = kind == "port" or not self.bus.is_open
        if reopened:
            self._wait_for_port(kind, attempt)
            fault_sid = None  # the port failed, not the servo: the scan says which servos need a reboot
        time.sleep(BUS_SETTLE_S)  # let late status packets of the failed transaction arrive...
        self.bus.clear_input()  # ...and drop them, so no ping mistakes one for its answer
        silent, errors = self._scan()
        affected = set(silent) | set(errors)
        if fault_sid is not None and (comm or isinstance(fault, HardwareErrorFault)):
            affected.add(fault_sid)
        for sid in silent:
            self._log(sid, "silent", "detected", attempt, "no answer to ping")
        for sid, status in errors.items():
            kinds = "+".join(self.tables[sid].decode_errors(status))
            self._log(sid, kinds, "detected", attempt, f"hardware error status 0x{status:02x}")
        for n, sid in enumerate(sorted(affected)):
            if n:
                time.sleep(self.config.reboot_interval_s)
            acked = self.bus.reboot(sid)
            self._log(sid, kind, "reboot", attempt, "ack" if acked else "no-status")
        if comm and not reopened and self.config.reopen_port_on_comm_fault:
            self._wait_for_port(kind, attempt)
        if affected:
            self._wait_boot(sorted(affected), kind, attempt)
            for sid in sorted(affected):
                self._configure(sid)
            self._log(None, kind, "restore-settings", attempt, "ok", f"servos {sorted(affected)}")
        report = self._move_to_steps(np.asarray(self.rig.home_step, dtype=np.int64))
        if not report.converged:
            raise BusFault(f"homing did not reach the home pose within {self.step_rule.step_timeout_s} s", "home-timeout")
        self._log(None, kind, "home", attempt, "ok", f"{report.duration_s:.2f} s")
        silent, errors = self._scan()
        if silent or errors:
            raise BusFault(f"after recovery: silent {silent}, hardware errors {errors}", "verify", (silent or list(errors))[0])
        self._log(None, kind, "verify", attempt, "ok")

    def _wait_for_port(self, kind: str, attempt: int | str) -> None:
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
                    self._log(None, "port", "reopen-port", attempt, "failed", str(exc))
                    raise CommFault(f"the port did not come back within {self.config.port_reopen_timeout_s} s: {exc}",
                                    "port") from exc
                time.sleep(PORT_POLL_S)
        self._log(None, kind, "reopen-port", attempt, "ok", f"{time.monotonic() - t0:.2f} s")

    def _wait_boot(self, ids: list[int], kind: str, attempt: int | str) -> None:
        cfg = self.config
        deadline = time.monotonic() + cfg.boot_timeout_s
        waiting = list(ids)
        t0 = time.monotonic()
        while waiting:
            waiting = [sid for sid in waiting if self.bus.try_ping(sid, retries=0) is None]
            if not waiting:
                break
            if time.monotonic() >= deadline:
                self._log(waiting[0], "silent", "wait-boot", attempt, "failed", f"no answer after {cfg.boot_timeout_s} s: {waiting}")
                raise CommFault(f"servo(s) {waiting} did not answer within {cfg.boot_timeout_s} s of a reboot", "silent", waiting[0])
            time.sleep(0.02)
        time.sleep(cfg.boot_grace_s)
        self._log(None, kind, "wait-boot", attempt, "ok", f"{time.monotonic() - t0:.2f} s")

    def _manual_mode(self, fault: BackendFault) -> None:
        kind, sid = fault_kind(fault), getattr(fault, "servo_id", None)
        n = self.config.max_recovery_attempts
        summary = f"{n} automatic recovery attempt(s) failed after: {fault}"
        op = self.operator
        if not op.available():
            self._log(sid, kind, "given-up", "manual", "no-operator", summary)
            raise RigUnavailableError(
                f"{summary}. No terminal to ask an operator (manual mode needs one): check the servo "
                f"{sid if sid is not None else ''} power and cables, run `gripper-twin rig-check`, then resume."
            ) from fault
        while True:
            self._log(sid, kind, "manual", "manual", "asking", summary)
            choice = op.choose(summary, self.config.manual_timeout_s)
            self._log(sid, kind, "operator", "manual", choice or "no-answer")
            if choice in (None, "quit"):
                raise RigUnavailableError(f"the operator {'quit' if choice else 'did not answer'} after: {fault}") from fault
            if choice == "continue":
                return
            try:
                if choice == "reboot":
                    self._recovery_attempt(fault, "manual")
                    return
                report = self._move_to_steps(np.asarray(self.rig.home_step, dtype=np.int64))
                if report.converged:
                    self._log(None, kind, "home", "manual", "ok")
                    return
                self._log(None, kind, "home", "manual", "failed", "did not converge")
            except BackendFault as failure:
                self._log(getattr(failure, "servo_id", None), fault_kind(failure), "attempt-failed", "manual", "failed", str(failure))
                summary = f"manual {choice} failed: {failure}"


def _counts(counter: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(counter.items(), key=lambda kv: str(kv[0]))) or "none"


__all__ = ["DynamixelBackend", "NoOperator", "RigConnectionError", "TerminalOperator"]
