"""Control tables of the rig's two servo models, in one place for the backend and the virtual rig.

Sources: ROBOTIS e-Manual, XL-320 (docs/en/dxl/x/xl320) and XL330-M077-T (docs/en/dxl/x/xl330-m077)
control tables, and docs/sources.md ("Servos"). Each register has its address, size, access
(R or RW), area (EEPROM or RAM), initial value and writable range as the manual gives them; where
the manual gives no initial value ("-") the servo computes it at boot (see `boot_value`).

The real backend only ever names registers by their key (`XL320["goal_position"]`), never by a
bare number, and the virtual rig builds each emulated servo's memory from the same table.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

# Datasheet figures (docs/sources.md, "Servos"; e-Manual specifications).
XL320_STALL_NM = 0.39  # at 7.4 V
XL320_NO_LOAD_RAD_S = 114.0 * 2.0 * math.pi / 60.0  # 114 rpm at 7.4 V
XL330_STALL_NM = 0.215  # at 5.0 V, 1.47 A
XL330_STALL_CURRENT_MA = 1470.0
XL330_NO_LOAD_RAD_S = 383.0 * 2.0 * math.pi / 60.0  # 383 rpm at 5.0 V
XL330_VELOCITY_RPM_PER_UNIT = 0.229  # Present Velocity / Profile Velocity unit


class Access(enum.Enum):
    R = "R"
    RW = "RW"


class Area(enum.Enum):
    EEPROM = "EEPROM"  # persistent; writable only while torque is off (ROM lock)
    RAM = "RAM"  # reset to its initial values at every boot


@dataclass(frozen=True)
class Register:
    key: str  # the name code uses, the same for both models where the meaning is the same
    label: str  # ROBOTIS's data name
    address: int
    size: int  # bytes, little endian
    access: Access
    area: Area
    initial: int | None  # None: computed at boot or live (present values)
    minimum: int | None = None  # writable range (RW registers)
    maximum: int | None = None
    signed: bool = False

    @property
    def end(self) -> int:
        return self.address + self.size

    def encode(self, value: int) -> bytes:
        return int(value).to_bytes(self.size, "little", signed=self.signed)

    def decode(self, data: bytes | bytearray | list[int]) -> int:
        return int.from_bytes(bytes(data[: self.size]), "little", signed=self.signed)


@dataclass(frozen=True, eq=False)  # compared and hashed by identity: one object per model
class ControlTable:
    model_name: str
    model_number: int
    registers: tuple[Register, ...]
    # Hardware Error Status bits -> fault kind ("overload", "overheat", "voltage", ...).
    error_bits: dict[int, str] = field(default_factory=dict)
    # LED register values this model accepts (XL-320: 3-bit colour, XL330: on/off).
    led_values: tuple[int, ...] = (0, 1)

    def __post_init__(self) -> None:
        by_key = {r.key: r for r in self.registers}
        if len(by_key) != len(self.registers):
            raise ValueError(f"{self.model_name}: duplicate register keys")
        previous_end = 0
        for reg in sorted(self.registers, key=lambda r: r.address):
            if reg.address < previous_end:
                raise ValueError(f"{self.model_name}: register {reg.key} overlaps the one before it")
            previous_end = reg.end
        object.__setattr__(self, "_by_key", by_key)

    def __getitem__(self, key: str) -> Register:
        try:
            return self._by_key[key]  # type: ignore[attr-defined]
        except KeyError:
            raise KeyError(
                f"{self.model_name} has no register {key!r}; it has: {', '.join(self._by_key)}"  # type: ignore[attr-defined]
            ) from None

    def __contains__(self, key: str) -> bool:
        return key in self._by_key  # type: ignore[attr-defined]

    @property
    def size(self) -> int:
        """Bytes of memory the table spans (the last register's end)."""
        return max(r.end for r in self.registers)

    @property
    def ram_start(self) -> int:
        return min(r.address for r in self.registers if r.area is Area.RAM)

    def register_at(self, address: int) -> Register | None:
        """The register that holds byte `address`, or None in a gap."""
        for reg in self.registers:
            if reg.address <= address < reg.end:
                return reg
        return None

    def decode_errors(self, status: int) -> list[str]:
        """Hardware Error Status value to fault kinds, e.g. 0b101 -> ['overload', 'voltage']."""
        kinds = [name for bit, name in sorted(self.error_bits.items()) if status & (1 << bit)]
        unknown = status & ~sum(1 << bit for bit in self.error_bits)
        if unknown:
            kinds.append(f"unknown-bits-0x{unknown:02x}")
        return kinds


R, RW = Access.R, Access.RW
EEPROM, RAM = Area.EEPROM, Area.RAM

# XL-320 (model number 350), Protocol 2.0 only. Positions 0..1023 over 300 deg.
XL320 = ControlTable(
    model_name="XL-320",
    model_number=350,
    registers=(
        Register("model_number", "Model Number", 0, 2, R, EEPROM, 350),
        Register("firmware_version", "Firmware Version", 2, 1, R, EEPROM, None),
        Register("id", "ID", 3, 1, RW, EEPROM, 1, 0, 252),
        Register("baud_rate", "Baud Rate", 4, 1, RW, EEPROM, 3, 0, 3),
        Register("return_delay_time", "Return Delay Time", 5, 1, RW, EEPROM, 250, 0, 254),
        Register("min_position_limit", "CW Angle Limit", 6, 2, RW, EEPROM, 0, 0, 1023),
        Register("max_position_limit", "CCW Angle Limit", 8, 2, RW, EEPROM, 1023, 0, 1023),
        Register("operating_mode", "Control Mode", 11, 1, RW, EEPROM, 2, 1, 2),
        Register("temperature_limit", "Temperature Limit", 12, 1, RW, EEPROM, 65, 0, 150),
        Register("min_voltage_limit", "Min Voltage Limit", 13, 1, RW, EEPROM, 60, 50, 250),
        Register("max_voltage_limit", "Max Voltage Limit", 14, 1, RW, EEPROM, 90, 50, 250),
        Register("max_torque", "Max Torque", 15, 2, RW, EEPROM, 1023, 0, 1023),
        Register("status_return_level", "Status Return Level", 17, 1, RW, EEPROM, 2, 0, 2),
        Register("shutdown", "Shutdown", 18, 1, RW, EEPROM, 3, 0, 7),
        Register("torque_enable", "Torque Enable", 24, 1, RW, RAM, 0, 0, 1),
        Register("led", "LED", 25, 1, RW, RAM, 0, 0, 7),
        Register("d_gain", "D Gain", 27, 1, RW, RAM, 0, 0, 254),
        Register("i_gain", "I Gain", 28, 1, RW, RAM, 0, 0, 254),
        Register("p_gain", "P Gain", 29, 1, RW, RAM, 32, 0, 254),
        Register("goal_position", "Goal Position", 30, 2, RW, RAM, None, 0, 1023),
        Register("moving_speed", "Moving Speed", 32, 2, RW, RAM, None, 0, 2047),
        Register("torque_limit", "Torque Limit", 35, 2, RW, RAM, None, 0, 1023),
        Register("present_position", "Present Position", 37, 2, R, RAM, None),
        Register("present_speed", "Present Speed", 39, 2, R, RAM, None),
        Register("present_load", "Present Load", 41, 2, R, RAM, None),
        Register("present_voltage", "Present Voltage", 45, 1, R, RAM, None),  # 0.1 V
        Register("present_temperature", "Present Temperature", 46, 1, R, RAM, None),  # deg C
        Register("registered_instruction", "Registered Instruction", 47, 1, R, RAM, 0),
        Register("moving", "Moving", 49, 1, R, RAM, 0),
        Register("hardware_error_status", "Hardware Error Status", 50, 1, R, RAM, 0),
        Register("punch", "Punch", 51, 2, RW, RAM, 32, 0, 1023),
    ),
    # docs/sources.md / e-Manual "Shutdown(18)": bit0 overload, bit1 overheating, bit2 input voltage.
    error_bits={0: "overload", 1: "overheat", 2: "voltage"},
    # e-Manual "LED(25)": bit0 red, bit1 green, bit2 blue; combinations mix.
    led_values=tuple(range(8)),
)

# XL330-M077-T (model number 1190), the valve's absolute encoder. 4096 steps per turn.
XL330_M077 = ControlTable(
    model_name="XL330-M077-T",
    model_number=1190,
    registers=(
        Register("model_number", "Model Number", 0, 2, R, EEPROM, 1190),
        Register("model_information", "Model Information", 2, 4, R, EEPROM, 0),
        Register("firmware_version", "Firmware Version", 6, 1, R, EEPROM, None),
        Register("id", "ID", 7, 1, RW, EEPROM, 1, 0, 252),
        Register("baud_rate", "Baud Rate", 8, 1, RW, EEPROM, 1, 0, 6),
        Register("return_delay_time", "Return Delay Time", 9, 1, RW, EEPROM, 250, 0, 254),
        Register("drive_mode", "Drive Mode", 10, 1, RW, EEPROM, 0, 0, 5),
        Register("operating_mode", "Operating Mode", 11, 1, RW, EEPROM, 3, 0, 16),
        Register("secondary_id", "Secondary(Shadow) ID", 12, 1, RW, EEPROM, 255, 0, 255),
        Register("protocol_type", "Protocol Type", 13, 1, RW, EEPROM, 2, 2, 22),
        Register("homing_offset", "Homing Offset", 20, 4, RW, EEPROM, 0, -1_044_479, 1_044_479, True),
        Register("moving_threshold", "Moving Threshold", 24, 4, RW, EEPROM, 10, 0, 1023),
        Register("temperature_limit", "Temperature Limit", 31, 1, RW, EEPROM, 70, 0, 100),
        Register("max_voltage_limit", "Max Voltage Limit", 32, 2, RW, EEPROM, 70, 31, 70),
        Register("min_voltage_limit", "Min Voltage Limit", 34, 2, RW, EEPROM, 35, 31, 70),
        Register("pwm_limit", "PWM Limit", 36, 2, RW, EEPROM, 885, 0, 885),
        Register("current_limit", "Current Limit", 38, 2, RW, EEPROM, 1750, 0, 1750),
        Register("velocity_limit", "Velocity Limit", 44, 4, RW, EEPROM, 1620, 0, 2047),
        Register("max_position_limit", "Max Position Limit", 48, 4, RW, EEPROM, 4095, 0, 4095),
        Register("min_position_limit", "Min Position Limit", 52, 4, RW, EEPROM, 0, 0, 4095),
        Register("startup_configuration", "Startup Configuration", 60, 1, RW, EEPROM, 0, 0, 3),
        Register("pwm_slope", "PWM Slope", 62, 1, RW, EEPROM, 140, 1, 255),
        Register("shutdown", "Shutdown", 63, 1, RW, EEPROM, 53, 0, 255),
        Register("torque_enable", "Torque Enable", 64, 1, RW, RAM, 0, 0, 1),
        Register("led", "LED", 65, 1, RW, RAM, 0, 0, 1),
        Register("status_return_level", "Status Return Level", 68, 1, RW, RAM, 2, 0, 2),
        Register("registered_instruction", "Registered Instruction", 69, 1, R, RAM, 0),
        Register("hardware_error_status", "Hardware Error Status", 70, 1, R, RAM, 0),
        Register("velocity_i_gain", "Velocity I Gain", 76, 2, RW, RAM, 400, 0, 16383),
        Register("velocity_p_gain", "Velocity P Gain", 78, 2, RW, RAM, 40, 0, 16383),
        Register("position_d_gain", "Position D Gain", 80, 2, RW, RAM, 0, 0, 16383),
        Register("position_i_gain", "Position I Gain", 82, 2, RW, RAM, 400, 0, 16383),
        Register("position_p_gain", "Position P Gain", 84, 2, RW, RAM, 400, 0, 16383),
        Register("feedforward_2nd_gain", "Feedforward 2nd Gain", 88, 2, RW, RAM, 0, 0, 16383),
        Register("feedforward_1st_gain", "Feedforward 1st Gain", 90, 2, RW, RAM, 0, 0, 16383),
        Register("bus_watchdog", "Bus Watchdog", 98, 1, RW, RAM, 0, 0, 127),
        Register("goal_pwm", "Goal PWM", 100, 2, RW, RAM, 0, -885, 885, True),
        Register("goal_current", "Goal Current", 102, 2, RW, RAM, 0, -1750, 1750, True),
        Register("goal_velocity", "Goal Velocity", 104, 4, RW, RAM, 0, -1620, 1620, True),
        Register("profile_acceleration", "Profile Acceleration", 108, 4, RW, RAM, 0, 0, 32767),
        Register("profile_velocity", "Profile Velocity", 112, 4, RW, RAM, 0, 0, 32767),
        Register("goal_position", "Goal Position", 116, 4, RW, RAM, None, 0, 4095, True),
        Register("realtime_tick", "Realtime Tick", 120, 2, R, RAM, None),
        Register("moving", "Moving", 122, 1, R, RAM, 0),
        Register("moving_status", "Moving Status", 123, 1, R, RAM, 0),
        Register("present_pwm", "Present PWM", 124, 2, R, RAM, None, signed=True),
        Register("present_load", "Present Current", 126, 2, R, RAM, None, signed=True),  # mA
        Register("present_speed", "Present Velocity", 128, 4, R, RAM, None, signed=True),
        Register("present_position", "Present Position", 132, 4, R, RAM, None, signed=True),
        Register("velocity_trajectory", "Velocity Trajectory", 136, 4, R, RAM, None, signed=True),
        Register("position_trajectory", "Position Trajectory", 140, 4, R, RAM, None, signed=True),
        Register("present_voltage", "Present Input Voltage", 144, 2, R, RAM, None),  # 0.1 V
        Register("present_temperature", "Present Temperature", 146, 1, R, RAM, None),
        Register("backup_ready", "Backup Ready", 147, 1, R, RAM, 0),
    ),
    # e-Manual X series "Hardware Error Status(70)": bit0 input voltage, bit2 overheating,
    # bit3 motor encoder, bit4 electrical shock, bit5 overload.
    error_bits={0: "voltage", 2: "overheat", 3: "encoder", 4: "electrical-shock", 5: "overload"},
    led_values=(0, 1),
)

MODELS: dict[int, ControlTable] = {t.model_number: t for t in (XL320, XL330_M077)}


def model_name(model_number: int) -> str:
    table = MODELS.get(model_number)
    return table.model_name if table else f"unknown model {model_number}"


def fault_bit(table: ControlTable, kind: str) -> int:
    """The Hardware Error Status bit value for a fault kind on this model (e.g. XL-320 overload -> 1)."""
    for bit, name in table.error_bits.items():
        if name == kind:
            return 1 << bit
    raise ValueError(
        f"{table.model_name} has no hardware error {kind!r}; it reports: {', '.join(table.error_bits.values())}"
    )
