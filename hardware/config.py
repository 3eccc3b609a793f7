"""Bus and recovery settings of the real rig (the rig's geometry and limits live in twin.rig).

Defaults are the lab's rig (Cutler et al., "Benchmarking Reinforcement Learning Methods for
Dexterous Robotic Manipulation with a Three-Fingered Gripper", and the lab's rig configuration):
U2D2 on /dev/ttyUSB0 at 1,000,000 baud, Protocol 2.0; the lab's reboot sequence reboots each servo
~0.5 s apart, reopens the port, waits ~5 s and homes, up to 5 times, then hands over to an operator.

Below recovery sits the packet retry: a lost or corrupt status packet is sent for again up to
`packet_retries` times within `packet_retry_budget_s` before it counts as a fault (hardware.bus).
The SDK waits ~34 ms for a status packet (PortHandler: 2 x its 16 ms latency timer + 2 ms, plus
the packet's time on the wire), and after a time-out the bus listens `late_window_ms` (34 ms)
longer before its next request, so that a late answer is dropped, not taken for the next one's:
3 retries of a silent servo cost ~0.24 s, inside the 0.5 s budget (twice that, for a loaded host).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from dynamixel_sdk.port_handler import LATENCY_TIMER

from hardware.control_table import XL320

DEFAULT_PORT = "/dev/ttyUSB0"
DEFAULT_BAUDRATE = 1_000_000
SUPPORTED_BAUDRATES = (9600, 57600, 115200, 1_000_000)  # XL-320 Baud Rate register values 0..3

# What dynamixel_sdk's PortHandler.setPacketTimeout adds to a status packet's time on the wire:
# twice the USB adapter's latency timer (the U2D2's FTDI chip holds bytes up to 16 ms) and 2 ms.
SDK_TIMEOUT_SLACK_MS = 2.0 * LATENCY_TIMER + 2.0
# After a time-out, how long the bus listens for the late answer before its next request: as long
# again as the SDK's slack (hardware.bus; the virtual rig's `late` fault lands in the middle of it).
DEFAULT_LATE_WINDOW_MS = SDK_TIMEOUT_SLACK_MS

# XL-320 LED colours (e-Manual, LED(25)): 1 red, 2 green, 4 blue. One per finger, so a look at
# the rig tells which finger is which (and a servo that rebooted shows up dark).
LED_RED, LED_GREEN, LED_BLUE = 1, 2, 4


@dataclass(frozen=True)
class BusConfig:
    port: str = DEFAULT_PORT
    baudrate: int = DEFAULT_BAUDRATE
    protocol_version: float = 2.0
    # A lost or corrupt status packet: send the transaction again this often, within this time.
    packet_retries: int = 3
    packet_retry_budget_s: float = 0.5
    # After a request timed out (or its answer was corrupt): listen this long before the next
    # request; what arrives is late, counted in BusStats.late and dropped (hardware.bus).
    late_window_ms: float = DEFAULT_LATE_WINDOW_MS
    # Lock the port (flock) so that a second program cannot talk on the same bus.
    exclusive: bool = True
    # After the port failed (cable pulled), wait this long for the device to come back per attempt.
    port_reopen_timeout_s: float = 5.0
    # close(): home the fingers, then turn every joint's torque off (the rig left cool and safe;
    # the XL-320's 238:1 gearbox holds the pose). False: leave the servos as they are.
    relax_on_close: bool = True
    # Recovery (the lab's: reboot each servo ~0.5 s apart, reopen the port, wait ~5 s, home; 5 tries).
    max_recovery_attempts: int = 5
    reboot_interval_s: float = 0.5
    boot_timeout_s: float = 5.0  # after rebooting, wait at most this long for every servo to answer
    boot_grace_s: float = 0.1  # once they all answer, let them settle this long
    reopen_port_on_comm_fault: bool = True
    # Manual mode after the last automatic attempt: the operator answers within this time.
    manual_timeout_s: float = 120.0
    # Settings written at connect and after every reboot.
    finger_leds: tuple[int, int, int] = (LED_RED, LED_GREEN, LED_BLUE)
    valve_led: int = 1
    write_angle_limits: bool = True  # copy RigConfig's joint limits into CW/CCW Angle Limit (EEPROM)
    return_delay_time_raw: int | None = None  # write Return Delay Time (2 us units) if set
    verify_writes: bool = True  # read settings back after writing them
    verify_sync_read: bool = True  # at connect, check the Sync Read against per-servo reads
    joint_read: str = "sync"  # "sync" (Sync Read) or "single" (one READ per servo)

    def __post_init__(self) -> None:
        if self.protocol_version != 2.0:
            raise ValueError(
                f"protocol_version {self.protocol_version}: the XL-320 and XL330 speak Protocol 2.0 only"
            )
        if self.baudrate not in SUPPORTED_BAUDRATES:
            raise ValueError(
                f"baudrate {self.baudrate} is not one the XL-320 supports; use one of "
                f"{', '.join(map(str, SUPPORTED_BAUDRATES))} (the rig runs at 1000000)"
            )
        for name in ("max_recovery_attempts", "packet_retries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a whole number >= 0, got {value!r}")
        for name in ("exclusive", "relax_on_close", "reopen_port_on_comm_fault", "write_angle_limits",
                     "verify_writes", "verify_sync_read"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("reboot_interval_s", "boot_timeout_s", "boot_grace_s", "manual_timeout_s",
                     "packet_retry_budget_s", "port_reopen_timeout_s", "late_window_ms"):
            value = getattr(self, name)
            unit = "milliseconds" if name.endswith("_ms") else "seconds"
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{name} must be a number of {unit}, got {value!r}")
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0 {unit}, got {value}")
        if len(self.finger_leds) != 3 or any(v not in XL320.led_values for v in self.finger_leds):
            raise ValueError(f"finger_leds needs 3 XL-320 LED values in 0..7, got {self.finger_leds}")
        if self.joint_read not in ("sync", "single"):
            raise ValueError(f"joint_read must be 'sync' or 'single', got {self.joint_read!r}")
        if self.return_delay_time_raw is not None and not 0 <= self.return_delay_time_raw <= 254:
            raise ValueError(f"return_delay_time_raw must be in 0..254, got {self.return_delay_time_raw}")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def from_options(cls, options: dict[str, Any], **base: Any) -> tuple["BusConfig", dict[str, Any]]:
        """Split `options` into a BusConfig (its fields) and the rest."""
        names = set(cls.field_names())
        mine = {k: v for k, v in options.items() if k in names}
        rest = {k: v for k, v in options.items() if k not in names}
        if "finger_leds" in mine:
            mine["finger_leds"] = tuple(mine["finger_leds"])
        return cls(**{**base, **mine}), rest
