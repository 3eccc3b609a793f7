"""The bus client: Dynamixel Protocol 2.0 over `dynamixel_sdk`, with faults as exceptions.

Every transaction goes through the SDK's PortHandler/PacketHandler (GroupSyncWrite for goals,
GroupSyncRead's instruction packet and PacketHandler.readRx for the positions, so that each
servo's status error byte is seen; GroupSyncRead.rxPacket itself drops it). Faults come out as
`twin.backend.BackendFault` subclasses naming the servo and the kind of fault:

- `CommFault`: "lost" (no status packet before the SDK's timeout), "corrupt" (bad CRC or a
  truncated packet), "port" (the serial device failed);
- `HardwareErrorFault`: the status packet's Alert bit; the kind comes from the servo's Hardware
  Error Status register ("overload", "overheat", "voltage"...);
- `RejectedFault`: the servo answered with an error number (access, range, ...).

Registers are always named by key from hardware.control_table; sizes and signs come from there.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import serial
from dynamixel_sdk import (
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from hardware.config import BusConfig
from hardware.control_table import ControlTable
from hardware.protocol import ALERT_BIT, ErrorNumber
from twin.backend import BackendFault, RigUnavailableError

log = logging.getLogger(__name__)


class BusFault(BackendFault):
    """A fault on the bus, tied to one servo where it is known."""

    def __init__(self, message: str, kind: str, servo_id: int | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.servo_id = servo_id


class CommFault(BusFault):
    pass


class HardwareErrorFault(BusFault):
    def __init__(self, message: str, kind: str, servo_id: int, error_status: int | None) -> None:
        super().__init__(message, kind, servo_id)
        self.error_status = error_status


class RejectedFault(BusFault):
    pass


class RigConnectionError(RigUnavailableError):
    """The rig is not there as configured (port, a servo missing or of the wrong model)."""


def _comm_kind(result: int) -> str:
    if result == COMM_RX_TIMEOUT:
        return "lost"
    if result == COMM_RX_CORRUPT:
        return "corrupt"
    return "port"


@dataclass
class BusStats:
    transactions: Counter = field(default_factory=Counter)
    faults: Counter = field(default_factory=Counter)


class DynamixelBus:
    """One serial port, the servos on it, and their control tables (by ID)."""

    def __init__(self, config: BusConfig, tables: dict[int, ControlTable]) -> None:
        self.config = config
        self.tables = dict(tables)
        self.port: PortHandler | None = None
        self.packet = PacketHandler(config.protocol_version)
        self.stats = BusStats()
        self._sync_writers: dict[tuple[int, int], GroupSyncWrite] = {}
        self._sync_readers: dict[tuple[int, int, tuple[int, ...]], GroupSyncRead] = {}

    # --- port ---------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self.port is not None and self.port.is_open

    def open(self) -> None:
        cfg = self.config
        port = PortHandler(cfg.port)
        try:
            opened = port.openPort() and port.setBaudRate(cfg.baudrate)
        except (serial.SerialException, OSError) as exc:
            raise RigConnectionError(
                f"cannot open the servo bus on {cfg.port}: {exc}. Check that the U2D2 is plugged in "
                f"(ls /dev/ttyUSB*), that you may use it (group 'dialout'), and pass --port if it "
                "has another name."
            ) from exc
        if not opened:
            raise RigConnectionError(f"cannot set {cfg.baudrate} baud on {cfg.port}")
        self.port = port
        self._sync_writers.clear()
        self._sync_readers.clear()
        log.info("servo bus open on %s at %d baud", cfg.port, cfg.baudrate)

    def close(self) -> None:
        if self.port is not None:
            try:
                if self.port.is_open:
                    self.port.closePort()
            finally:
                self.port = None
                self._sync_writers.clear()
                self._sync_readers.clear()

    def reopen(self) -> None:
        """Close and reopen the port (the lab's fix after a burst of lost packets)."""
        self.close()
        time.sleep(0.01)
        self.open()

    def _port(self) -> PortHandler:
        if self.port is None or not self.port.is_open:
            raise CommFault(f"the servo bus on {self.config.port} is not open", "port")
        self.port.is_using = False  # a transaction interrupted by an exception must not wedge it
        return self.port

    # --- helpers ------------------------------------------------------------------------------
    def table(self, servo_id: int) -> ControlTable:
        try:
            return self.tables[servo_id]
        except KeyError:
            raise KeyError(f"no control table for servo ID {servo_id}; known IDs: {sorted(self.tables)}") from None

    def _comm(self, result: int, servo_id: int | None, what: str) -> None:
        if result == COMM_SUCCESS:
            return
        kind = _comm_kind(result)
        self.stats.faults[kind] += 1
        who = f"servo {servo_id}" if servo_id is not None else "the bus"
        raise CommFault(f"{what}: {who}: {self.packet.getTxRxResult(result)}", kind, servo_id)

    def _status(self, error: int, servo_id: int, what: str) -> None:
        if error & ALERT_BIT:
            status = self._try_error_status(servo_id)
            kinds = self.table(servo_id).decode_errors(status) if status else []
            kind = "+".join(kinds) if kinds else "hardware-error"
            self.stats.faults[kind] += 1
            detail = f"Hardware Error Status 0x{status:02x}" if status is not None else "Hardware Error Status unreadable"
            raise HardwareErrorFault(f"{what}: servo {servo_id} reports {kind} ({detail})", kind, servo_id, status)
        number = error & ~ALERT_BIT
        if number:
            name = ErrorNumber(number).name if number in ErrorNumber._value2member_map_ else hex(number)
            self.stats.faults["rejected"] += 1
            raise RejectedFault(f"{what}: servo {servo_id} rejected it ({name} error)", "rejected", servo_id)

    def _try_error_status(self, servo_id: int) -> int | None:
        reg = self.table(servo_id)["hardware_error_status"]
        value, result, _ = self.packet.read1ByteTxRx(self._port(), servo_id, reg.address)
        return int(value) if result == COMM_SUCCESS else None

    # --- transactions -------------------------------------------------------------------------
    def ping(self, servo_id: int) -> int:
        """The servo's model number; CommFault if it does not answer."""
        self.stats.transactions["ping"] += 1
        model, result, error = self.packet.ping(self._port(), servo_id)
        self._comm(result, servo_id, "ping")
        return int(model)

    def try_ping(self, servo_id: int) -> int | None:
        try:
            return self.ping(servo_id)
        except CommFault:
            return None

    def read(self, servo_id: int, key: str, *, alert_ok: bool = False) -> int:
        """One register by READ. `alert_ok`: a set Alert bit is not a fault (diagnostic reads)."""
        reg = self.table(servo_id)[key]
        self.stats.transactions["read"] += 1
        data, result, error = self.packet.readTxRx(self._port(), servo_id, reg.address, reg.size)
        self._comm(result, servo_id, f"read {key}")
        self._status(error & ~ALERT_BIT if alert_ok else error, servo_id, f"read {key}")
        return reg.decode(data)

    def write(self, servo_id: int, key: str, value: int) -> None:
        reg = self.table(servo_id)[key]
        self.stats.transactions["write"] += 1
        result, error = self.packet.writeTxRx(self._port(), servo_id, reg.address, reg.size, list(reg.encode(value)))
        self._comm(result, servo_id, f"write {key}={value}")
        self._status(error, servo_id, f"write {key}={value}")

    def write_verified(self, servo_id: int, key: str, value: int) -> None:
        self.write(servo_id, key, value)
        if self.config.verify_writes:
            got = self.read(servo_id, key)
            if got != value:
                raise RejectedFault(
                    f"servo {servo_id}: wrote {key}={value} but it reads back {got}", "rejected", servo_id
                )

    def sync_write(self, key: str, values: dict[int, int]) -> None:
        """One Sync Write of `key` to several servos of one model (no status packets come back)."""
        ids = list(values)
        reg = self.table(ids[0])[key]
        group = self._sync_writers.get((reg.address, reg.size))
        if group is None:
            group = GroupSyncWrite(self._port(), self.packet, reg.address, reg.size)
            self._sync_writers[(reg.address, reg.size)] = group
        group.clearParam()
        for sid, value in values.items():
            group.addParam(sid, list(reg.encode(value)))
        self.stats.transactions["sync_write"] += 1
        self._port()
        self._comm(group.txPacket(), None, f"sync write {key}")

    def sync_read(self, key: str, ids: tuple[int, ...]) -> dict[int, int]:
        """One Sync Read of `key` from several servos of one model; every status packet checked."""
        reg = self.table(ids[0])[key]
        group_key = (reg.address, reg.size, tuple(ids))
        group = self._sync_readers.get(group_key)
        port = self._port()
        if group is None:
            group = GroupSyncRead(port, self.packet, reg.address, reg.size)
            for sid in ids:
                group.addParam(sid)
            self._sync_readers[group_key] = group
        self.stats.transactions["sync_read"] += 1
        self._comm(group.txPacket(), None, f"sync read {key}")
        values: dict[int, int] = {}
        for sid in ids:
            data, result, error = self.packet.readRx(port, sid, reg.size)
            self._comm(result, sid, f"sync read {key}")
            self._status(error, sid, f"sync read {key}")
            values[sid] = reg.decode(data)
        return values

    def read_many(self, key: str, ids: tuple[int, ...]) -> dict[int, int]:
        """`key` from each servo by its own READ (the fallback when Sync Read is not available)."""
        return {sid: self.read(sid, key) for sid in ids}

    def reboot(self, servo_id: int) -> bool:
        """Protocol 2.0 REBOOT. True if the servo acknowledged; False if no status came back.

        FACTS.md: the first reboot can report a communication error although the servo did
        reboot, so a False here is not a failure; the caller checks with a ping afterwards.
        """
        self.stats.transactions["reboot"] += 1
        result, error = self.packet.reboot(self._port(), servo_id)
        if result != COMM_SUCCESS:
            log.info("reboot of servo %d: %s (it may have rebooted anyway)", servo_id, self.packet.getTxRxResult(result))
            return False
        return True

    def clear_input(self) -> None:
        if self.port is not None and self.port.is_open:
            self.port.clearPort()
