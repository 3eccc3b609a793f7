"""Emulated servo firmware: one control table's memory, its access rules and its side effects.

An `EmulatedServo` holds the bytes of its model's control table (hardware.control_table), checks
every write the way the firmware does (read-only registers, partial registers, ranges, the EEPROM
lock while torque is on), forwards goal/torque/speed settings to the `ServoWorld` and refreshes
its present-value registers from it before a read. Hardware errors behave as on the rig: the
error bit is set in Hardware Error Status, every status packet carries the Alert bit, the motor
output drops to 0 (XL-320 Alarm Shutdown sets Torque Limit to 0, the XL330 turns torque off) and
goals are ignored until a REBOOT clears it. A reboot restores the RAM area from the table's
initial values; the EEPROM area persists.
"""

from __future__ import annotations

import logging

import numpy as np

from hardware.control_table import (
    XL320,
    XL330_STALL_CURRENT_MA,
    XL330_VELOCITY_RPM_PER_UNIT,
    Access,
    Area,
    ControlTable,
    Register,
    fault_bit,
)
from hardware.protocol import ALERT_BIT, ErrorNumber
from hardware.virtual.world import ServoWorld
from twin.units import XL320_SPEED_RPM_PER_UNIT, XL320_WHEEL_MODE, XL330_STEPS_PER_REV

log = logging.getLogger(__name__)

BUS_VOLTAGE_DECIVOLT_XL320 = 77  # the rig's OpenCM 485 board at 7.7 V (docs/sources.md, "Bus")
BUS_VOLTAGE_DECIVOLT_XL330 = 50
IDLE_TEMPERATURE_C = 32
MOVING_THRESHOLD_RAD_S = 0.02
POSITION_MODE = 3  # the only XL330 operating mode the twin models (the rig uses it)
FIRMWARE_VERSION = {350: 29, 1190: 47}  # plausible current firmware of each model


class EmulatedServo:
    def __init__(self, table: ControlTable, servo_id: int, index: int, world: ServoWorld) -> None:
        self.table = table
        self.index = index
        self.world = world
        self.memory = bytearray(table.size)
        for reg in table.registers:
            if reg.initial is not None:
                self._poke(reg, reg.initial)
        self._poke(table["firmware_version"], FIRMWARE_VERSION.get(table.model_number, 1))
        self._poke(table["id"], servo_id)
        self.hardware_error = 0
        self.registered: tuple[int, bytes] | None = None
        self.reboots_received = 0
        self.boot()

    # --- raw memory ---------------------------------------------------------------------------
    def _poke(self, reg: Register, value: int) -> None:
        self.memory[reg.address : reg.end] = reg.encode(value)

    def peek(self, key: str) -> int:
        reg = self.table[key]
        return reg.decode(self.memory[reg.address : reg.end])

    @property
    def servo_id(self) -> int:
        return self.peek("id")

    @property
    def is_xl320(self) -> bool:
        return self.table is XL320

    @property
    def status_return_level(self) -> int:
        return self.peek("status_return_level")

    @property
    def return_delay_s(self) -> float:
        return self.peek("return_delay_time") * 2e-6  # 2 us per unit (e-Manual, Return Delay Time)

    def status_error(self) -> int:
        return ALERT_BIT if self.hardware_error else 0

    # --- life cycle ---------------------------------------------------------------------------
    def boot(self) -> None:
        """Power-up / REBOOT: RAM back to its initial values, errors cleared, torque off."""
        for reg in self.table.registers:
            if reg.area is Area.RAM and reg.initial is not None:
                self._poke(reg, reg.initial)
        self.hardware_error = 0
        self.registered = None
        self.world.set_torque_enabled(self.index, False)
        self.refresh()
        present = self.peek("present_position")
        if self.is_xl320:
            self._poke(self.table["goal_position"], int(np.clip(present, 0, 1023)))
            self.world.set_control_mode(self.index, self.peek("operating_mode"))  # EEPROM: kept over a boot
            self._poke(self.table["moving_speed"], 0)
            self._poke(self.table["torque_limit"], self.peek("max_torque"))  # e-Manual: copied at boot
            self.world.set_torque_limit_raw(self.index, self.peek("max_torque"))
            self.world.set_moving_speed_raw(self.index, 0)
        else:
            self._poke(self.table["goal_position"], present)
        self.world.set_goal_step(self.index, present)

    def raise_hardware_error(self, kind: str) -> None:
        """Set an error bit and shut the motor output down, as the Shutdown register asks."""
        bit = fault_bit(self.table, kind)
        self.hardware_error |= bit
        self._poke(self.table["hardware_error_status"], self.hardware_error)
        if self.is_xl320:
            self._poke(self.table["torque_limit"], 0)
            self.world.set_torque_limit_raw(self.index, 0)
        else:
            self._poke(self.table["torque_enable"], 0)
            self.world.set_torque_enabled(self.index, False)
        log.info("virtual servo %d: hardware error %s (status 0x%02x)", self.servo_id, kind, self.hardware_error)

    # --- present values from the world --------------------------------------------------------
    def refresh(self, valve_step: int | None = None) -> None:
        t = self.table
        vel = float(self.world.velocities_rad_s()[self.index])
        tau = float(self.world.torques_nm()[self.index])
        stall = float(self.world.stall_torque_nm[self.index])  # the world's own (an overlay may weaken it)
        if self.is_xl320:
            self._poke(t["present_position"], int(self.world.joint_steps()[self.index]))
            rpm = abs(vel) * 60.0 / (2 * np.pi)
            speed = min(int(round(rpm / XL320_SPEED_RPM_PER_UNIT)), 1023)
            self._poke(t["present_speed"], speed + (1024 if vel < 0 else 0))  # bit 10: CW
            load = min(int(round(abs(tau) / stall * 1023)), 1023)
            self._poke(t["present_load"], load + (1024 if tau < 0 else 0))
            self._poke(t["present_voltage"], BUS_VOLTAGE_DECIVOLT_XL320)
        else:
            step = int(self.world.valve_step() if valve_step is None else valve_step)
            self._poke(t["present_position"], step % XL330_STEPS_PER_REV)  # position mode: one turn
            rpm = vel * 60.0 / (2 * np.pi)
            self._poke(t["present_speed"], int(round(rpm / XL330_VELOCITY_RPM_PER_UNIT)))
            current = tau / stall * XL330_STALL_CURRENT_MA
            self._poke(t["present_load"], int(np.clip(round(current), -1750, 1750)))
            self._poke(t["present_voltage"], BUS_VOLTAGE_DECIVOLT_XL330)
        self._poke(t["present_temperature"], IDLE_TEMPERATURE_C)
        self._poke(t["moving"], int(abs(vel) > MOVING_THRESHOLD_RAD_S))
        self._poke(t["hardware_error_status"], self.hardware_error)
        self._poke(t["registered_instruction"], int(self.registered is not None))

    # --- instructions -------------------------------------------------------------------------
    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """READ: (error number, data). Gaps inside the table read as zeros, as on the servos."""
        if length < 1 or address < 0 or address + length > len(self.memory):
            return ErrorNumber.ACCESS, b""
        return ErrorNumber.NONE, bytes(self.memory[address : address + length])

    def check_write(self, address: int, data: bytes) -> tuple[int, list[tuple[Register, int]]]:
        """Validate a WRITE; return (error number, [(register, value)...]) without applying it."""
        end = address + len(data)
        if not data or address < 0 or end > len(self.memory):
            return ErrorNumber.ACCESS, []
        writes: list[tuple[Register, int]] = []
        a = address
        torque_on = self.peek("torque_enable") == 1
        while a < end:
            reg = self.table.register_at(a)
            if reg is None:
                return ErrorNumber.ACCESS, []  # an undefined address
            if reg.address != a or reg.end > end:
                return ErrorNumber.DATA_LENGTH, []  # only part of a register
            if reg.access is not Access.RW:
                return ErrorNumber.ACCESS, []
            if reg.area is Area.EEPROM and torque_on:
                return ErrorNumber.ACCESS, []  # EEPROM is locked while torque is on
            value = reg.decode(data[a - address : reg.end - address])
            lo, hi = self._range(reg, writes)
            if lo is not None and hi is not None and not lo <= value <= hi:
                limited = reg.key == "goal_position" and reg.minimum is not None and reg.minimum <= value <= reg.maximum
                return (ErrorNumber.DATA_LIMIT if limited else ErrorNumber.DATA_RANGE), []
            writes.append((reg, value))
            a = reg.end
        return ErrorNumber.NONE, writes

    def _range(self, reg: Register, earlier: list[tuple[Register, int]]) -> tuple[int | None, int | None]:
        if reg.key == "operating_mode" and not self.is_xl320:
            return POSITION_MODE, POSITION_MODE  # the twin models position control only
        if reg.key == "moving_speed" and self.is_xl320:
            mode = dict((r.key, v) for r, v in earlier).get("operating_mode", self.peek("operating_mode"))
            return (0, 2047) if mode == XL320_WHEEL_MODE else (0, 1023)  # joint mode: 0..1023 (e-Manual)
        if reg.key != "goal_position":
            return reg.minimum, reg.maximum
        return self.peek("min_position_limit"), self.peek("max_position_limit")

    def write(self, address: int, data: bytes) -> int:
        err, writes = self.check_write(address, data)
        if err:
            return err
        for reg, value in writes:
            self._apply(reg, value)
        return ErrorNumber.NONE

    def _apply(self, reg: Register, value: int) -> None:
        key = reg.key
        if key == "torque_enable" and value == 1 and self.hardware_error and not self.is_xl320:
            return  # the XL330 refuses torque while a hardware error is latched
        if key == "torque_limit" and self.hardware_error:
            return  # Alarm Shutdown holds the output at 0 until a reboot
        if key == "goal_position" and self.hardware_error:
            return  # goals are ignored until REBOOT
        self._poke(reg, value)
        i = self.index
        if key == "torque_enable":
            self.world.set_torque_enabled(i, bool(value))
        elif key == "goal_position":
            self.world.set_goal_step(i, value)
        elif key == "torque_limit":
            self.world.set_torque_limit_raw(i, value)
        elif key == "moving_speed":
            self.world.set_moving_speed_raw(i, value)
        elif key == "operating_mode" and self.is_xl320:
            self.world.set_control_mode(i, value)

    def reg_write(self, address: int, data: bytes) -> int:
        err, _ = self.check_write(address, data)
        if not err:
            self.registered = (address, bytes(data))
        return err

    def action(self) -> int:
        if self.registered is None:
            return ErrorNumber.INSTRUCTION  # e-Manual: Action without Reg Write
        address, data = self.registered
        self.registered = None
        return self.write(address, data)

    def factory_reset(self, option: int) -> int:
        """0xFF: everything; 0x01: all but ID; 0x02: all but ID and baud rate."""
        if option not in (0x01, 0x02, 0xFF):
            return ErrorNumber.DATA_RANGE
        keep = {0x01: ("id",), 0x02: ("id", "baud_rate"), 0xFF: ()}[option]
        kept = {k: self.peek(k) for k in keep}
        for reg in self.table.registers:
            if reg.initial is not None and reg.access is Access.RW:
                self._poke(reg, reg.initial)
        for k, v in kept.items():
            self._poke(self.table[k], v)
        self.boot()
        return ErrorNumber.NONE
