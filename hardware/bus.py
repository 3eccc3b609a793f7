"""The bus client: Dynamixel Protocol 2.0 over `dynamixel_sdk`, with faults as exceptions.

Every packet goes through the SDK: its PacketHandler frames, stuffs and checks them (txPacket,
rxPacket), GroupSyncWrite sends the goals, GroupSyncRead the Sync Read's instruction, and the port
is its PortHandler (`BusPort`, which waits for a status packet in select() where the SDK polls).
The bus itself pairs each status packet with its request (below), which the SDK does by ID alone.
Faults come out as `twin.backend.BackendFault` subclasses naming the servo and the kind of fault:

- `CommFault`: "lost" (no status packet before the SDK's timeout), "corrupt" (bad CRC or a
  truncated packet), "port" (the serial device failed: every SDK call runs under `_io`, which turns
  pyserial's SerialException, OSError and termios.error into this fault, so a pulled USB cable is a
  fault the backend recovers from, not a traceback);
- `HardwareErrorFault`: the status packet's Alert bit; the kind comes from the servo's Hardware
  Error Status register ("overload", "overheat", "voltage"...);
- `RejectedFault`: the servo answered with an error number (access, range, ...).

Registers are always named by key from hardware.control_table; sizes and signs come from there.

A lost or corrupt status packet is not yet a fault. The rig polls ten servos every 10 ms, so
even a healthy bus loses one now and then (the paper names "status packets that are not
recognised" as a daily problem). Each transaction that expects a status packet is sent again,
up to `BusConfig.packet_retries` times within `packet_retry_budget_s`; a Sync Read keeps every
answer that arrived and re-reads only the servos whose answer was lost. Only a servo that stays
silent past that bound raises a CommFault. Every retry is counted in `BusStats.retries` (by kind)
and `retries_by_servo`.

A late status packet is not an answer. Protocol 2.0 numbers no packets, so an answer that comes
after its request's time-out looks like the answer to the next request to that servo (the SDK's
txRxPacket takes the first status packet with the right ID: a late PING answer, model 350 = 0x015e,
read as Hardware Error Status 0x5e got a healthy servo rebooted). So a status packet answers a
request only if it comes from the servo asked, as a status packet, with the length the request
asks for (its data, or none with an error number), before the request's time-out; after a time-out
(or a corrupt answer) the bus listens `late_window_ms` before its next request, and before every
request it drops what is pending. Every status packet dropped so is counted in `BusStats.late`
(by servo), not as a fault: its request was retried as "lost" already, and a retry whose late
answer came in the window is not charged to the servo's `packet_retries` (it is slow, not silent).
A late answer that comes after the late window and has the very shape of the next request's answer
cannot be told from it.

The port is opened with an exclusive lock (pyserial's `exclusive`, an flock on the device), so a
second program on the same bus (`rig-check` while a run trains) is refused with the name and PID
of the one that holds it instead of interleaving its packets with the run's.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import termios
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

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
from dynamixel_sdk.protocol2_packet_handler import (
    PKT_ERROR,
    PKT_ID,
    PKT_INSTRUCTION,
    PKT_LENGTH_H,
    PKT_LENGTH_L,
    PKT_PARAMETER0,
)

from hardware.config import BusConfig
from hardware.control_table import ControlTable
from hardware.protocol import ALERT_BIT, ErrorNumber, Instruction, Packet, PacketDecoder, status_packet_bytes
from twin.backend import BackendFault, RigUnavailableError

log = logging.getLogger(__name__)

T = TypeVar("T")
# What a serial device raises when it goes away mid-transaction (USB cable pulled, the virtual
# rig killed): pyserial's own exception, the OS error under it, and termios on a flush.
PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
RETRYABLE_KINDS = ("lost", "corrupt")  # a packet problem: the transaction is sent again
STATUS_LENGTH_OVERHEAD = 4  # a status packet's LEN field beyond its data: instruction, error, CRC (2)
UNKNOWN_HARDWARE_ERROR = "hardware-error"  # an Alert bit whose Hardware Error Status could not be read
STALL_MS = 10.0  # a reader waking this late did not watch its time-out run out: it starts over (BusPort)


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


class BusPort(PortHandler):
    """dynamixel_sdk's PortHandler, waiting for a status packet instead of polling for it, and
    calling a packet lost only after watching the line stay silent up to the time-out.

    Waiting. The SDK's rxPacket calls readPort() in a loop until its packet time-out, and
    readPort() reads with pyserial's timeout 0: a busy loop that keeps a core and the GIL for up to
    34 ms per lost packet. A virtual rig serving from a thread of the same process needs the GIL
    back after every system call and every physics step of a poll, and waited up to the 5 ms
    switch interval each time (docs/rig.md: with two CPU-bound processes beside it, 50-57 of 900
    requests timed out; waiting instead, 0-4). So readPort() sleeps in select() (GIL released)
    until a byte is there or the time-out is up, then reads as the SDK does.

    Watching. The SDK's time-out is wall time, and it passes just as well while this process is
    not running (a loaded machine stops it for ~0.1 s at times, the rig's thread in it too): it
    woke past its deadline, found the line empty because the rig, stopped with it, had not written
    the rest yet, and called the packet lost. So a time-out counts only where the reader's own
    select() ran up to the deadline and returned on time (within `STALL_MS`); where the deadline
    passed otherwise (the reader busy or stopped), the packet's time-out starts over. On a real bus
    the answer is in the kernel's buffer by then: only a lost packet waits longer, by one time-out.
    """

    def __init__(self, port_name: str) -> None:
        super().__init__(port_name)
        self._watched = False  # this reader's select() saw the line silent until the deadline

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 - the SDK's names
        super().setPacketTimeout(packet_length)
        self._watched = False

    def setPacketTimeoutMillis(self, msec: float) -> None:  # noqa: N802
        super().setPacketTimeoutMillis(msec)
        self._watched = False

    def _look_again(self) -> float:
        """Start the packet's time-out over; return how long it is (ms)."""
        self.packet_start_time = self.getCurrentTime()
        return self.packet_timeout

    def readPort(self, length: int) -> bytes:  # noqa: N802
        if length > 0 and self.is_open and self.packet_timeout > 0 and self.ser.in_waiting == 0:
            left_ms = self.packet_timeout - self.getTimeSinceStart()
            if left_ms <= 0 and not self._watched:
                left_ms = self._look_again()  # the deadline passed while this reader was not watching
            if left_ms > 0:
                asleep_ms = self.getCurrentTime()
                select.select([self.ser.fileno()], [], [], left_ms / 1000.0)
                overslept_ms = self.getCurrentTime() - asleep_ms - left_ms
                self._watched = overslept_ms < STALL_MS
                if not self._watched and self.ser.in_waiting == 0:
                    self._look_again()  # it woke too late to have watched: once more
        data = super().readPort(length)
        if data:
            self._watched = False  # the line spoke: a later deadline must be watched anew
        return data


def _comm_kind(result: int) -> str:
    if result == COMM_RX_TIMEOUT:
        return "lost"
    if result == COMM_RX_CORRUPT:
        return "corrupt"
    return "port"


@dataclass
class BusStats:
    transactions: Counter = field(default_factory=Counter)  # by instruction
    faults: Counter = field(default_factory=Counter)  # every failed packet or error status, by kind
    retries: Counter = field(default_factory=Counter)  # transactions sent again, by the kind that failed
    retries_by_servo: Counter = field(default_factory=Counter)  # the same, by servo ID (0: the bus)
    late: Counter = field(default_factory=Counter)  # status packets that answered no request in time, by servo ID

    def snapshot(self) -> dict[str, dict]:
        return {name: dict(getattr(self, name))
                for name in ("transactions", "faults", "retries", "retries_by_servo", "late")}


def answers(rxpacket: list[int], servo_id: int, n_data: int) -> bool:
    """Whether `rxpacket` (a status packet as the SDK's rxPacket returns it, unstuffed) can be the
    answer to a request to `servo_id` for `n_data` data bytes: its ID, its instruction, and its
    length: the data asked for, or none with an error number (an instruction the servo refused)."""
    if rxpacket[PKT_ID] != servo_id or rxpacket[PKT_INSTRUCTION] != Instruction.STATUS:
        return False
    length = rxpacket[PKT_LENGTH_L] | rxpacket[PKT_LENGTH_H] << 8
    refused = length == STATUS_LENGTH_OVERHEAD and bool(rxpacket[PKT_ERROR] & ~ALERT_BIT)
    return length == STATUS_LENGTH_OVERHEAD + n_data or refused


def status_data(rxpacket: list[int]) -> list[int]:
    """A status packet's data: the bytes between its error byte and its CRC (none if refused)."""
    length = rxpacket[PKT_LENGTH_L] | rxpacket[PKT_LENGTH_H] << 8
    return list(rxpacket[PKT_PARAMETER0 + 1: PKT_PARAMETER0 + 1 + length - STATUS_LENGTH_OVERHEAD])


def port_holders(port: str) -> list[str]:
    """Who holds an flock on the serial device `port`: "PID N (command line)" per holder.

    Read from /proc/locks (Linux), matched by the device's inode; empty where that is not
    available or nobody holds one.
    """
    try:
        st = os.stat(port)
        lines = Path("/proc/locks").read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    want = (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
    holders: list[str] = []
    for line in lines:
        parts = line.split()
        if len(parts) < 6 or parts[1] != "FLOCK":  # "N: -> FLOCK ..." rows are waiters, not holders
            continue
        try:
            major, minor, inode = parts[5].split(":")
            if (int(major, 16), int(minor, 16), int(inode)) != want:
                continue
            pid = int(parts[4])
        except ValueError:
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            cmd = "?"
        holders.append(f"PID {pid} ({cmd or '?'})")
    return holders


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
        self._late_until = 0.0  # monotonic s: a request timed out; what comes before this is late

    # --- port ---------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self.port is not None and self.port.is_open

    def open(self) -> None:
        cfg = self.config
        port = BusPort(cfg.port)
        port.baudrate = cfg.baudrate  # openPort() opens at this rate: one open, one tcsetattr
        try:
            opened = port.openPort()
        except PORT_ERRORS as exc:
            raise RigConnectionError(
                f"cannot open the servo bus on {cfg.port}: {exc}. Check that the U2D2 is plugged in "
                f"(ls /dev/ttyUSB*), that you may use it (group 'dialout'), and pass --port if it "
                "has another name."
            ) from exc
        if not opened:
            raise RigConnectionError(f"cannot set {cfg.baudrate} baud on {cfg.port}")
        if cfg.exclusive:
            try:
                port.ser.exclusive = True  # pyserial: flock(LOCK_EX | LOCK_NB) on the device
            except PORT_ERRORS as exc:
                _close_quietly(port)
                if getattr(exc, "errno", None) not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise RigConnectionError(f"cannot lock the servo bus on {cfg.port}: {exc}") from exc
                holders = port_holders(cfg.port)
                who = ", ".join(holders) if holders else "another program"
                raise RigConnectionError(
                    f"the servo bus on {cfg.port} is in use by {who}: two programs on one bus corrupt each "
                    "other's packets. Stop that one first (a training run, rig-check, Dynamixel Wizard), "
                    "or wait until it ends."
                ) from exc
        self.port = port
        self._sync_writers.clear()
        self._sync_readers.clear()
        log.info("servo bus open on %s at %d baud", cfg.port, cfg.baudrate)

    def close(self) -> None:
        """Close the port (idempotent; a port whose device has gone is closed quietly)."""
        if self.port is not None:
            port, self.port = self.port, None
            self._sync_writers.clear()
            self._sync_readers.clear()
            _close_quietly(port)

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

    def _io(self, what: str, servo_id: int | None, call: Callable[[], T]) -> T:
        """Run one SDK call; a failing serial device becomes CommFault("port")."""
        try:
            return call()
        except PORT_ERRORS as exc:
            self.stats.faults["port"] += 1
            raise CommFault(
                f"{what}: the serial port {self.config.port} failed ({type(exc).__name__}: {exc}); "
                "is the U2D2's USB cable out?", "port", servo_id
            ) from exc

    def _retrying(self, what: str, servo_id: int | None, once: Callable[[], T], retries: int | None = None) -> T:
        """`once()` again after a lost or corrupt status packet, within the configured bound (its
        time counted from the first send: an earlier request's late window is waited out first).

        A retry is charged to the `retries` allowed only if the servo stayed silent: where the late
        window after a time-out brought the servo's answer after all (counted as late), the servo
        is alive and was slow, and it is asked again free; `packet_retry_budget_s` bounds it all."""
        cfg = self.config
        allowed = cfg.packet_retries if retries is None else retries
        self.clear_input()
        deadline = time.monotonic() + cfg.packet_retry_budget_s
        tries = 0
        while True:
            try:
                return once()
            except CommFault as fault:
                if fault.kind not in RETRYABLE_KINDS or time.monotonic() >= deadline:
                    raise
                if not self._answered_late([servo_id or 0])[servo_id or 0]:
                    if tries >= allowed:
                        raise
                    tries += 1
                self.stats.retries[fault.kind] += 1
                self.stats.retries_by_servo[servo_id or 0] += 1
                log.debug("%s: %s; sending it again (retry %d of %d)", what, fault, tries, allowed)

    def _answered_late(self, servo_ids: list[int]) -> dict[int, bool]:
        """Listen out the late window of a time-out: which of these servos' answers came after all."""
        before = {sid: self.stats.late[sid] for sid in servo_ids}
        self.clear_input()
        return {sid: self.stats.late[sid] > before[sid] for sid in servo_ids}

    # --- late packets -------------------------------------------------------------------------
    def _open_late_window(self) -> None:
        """A request got no good answer in time: its answer may still come. Until `late_window_ms`
        from now, whatever comes is late (`clear_input`, before the next request, waits it out)."""
        self._late_until = time.monotonic() + self.config.late_window_ms / 1000.0

    def _count_late(self, servo_id: int, when: str) -> None:
        self.stats.late[servo_id] += 1
        log.debug("late status packet from servo %d (%s): dropped, no answer to this request", servo_id, when)

    def clear_input(self) -> None:
        """Wait out the late window of a timed-out request, then drop every byte that is pending,
        counting each whole status packet among them in `BusStats.late`: so that no request takes
        an earlier one's answer. Runs before every request (the SDK's txPacket flushes the input
        too, but silently and without waiting)."""
        port = self.port
        if port is None or not port.is_open:
            return
        decoder = PacketDecoder()
        stray: list = []
        while True:
            pending = self._io("flush input", None, port.getBytesAvailable)
            if pending:
                stray += decoder.feed(bytes(self._io("flush input", None, lambda: port.readPort(pending))))
            left_s = self._late_until - time.monotonic()
            if left_s <= 0:
                break
            self._io("flush input", None, lambda: select.select([port.ser.fileno()], [], [], left_s))
        for item in stray:
            if isinstance(item, Packet) and item.is_status:
                self._count_late(item.servo_id, "before the next request")
            else:
                log.debug("dropped before the next request: %r", item)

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
            kind = "+".join(kinds) if kinds else UNKNOWN_HARDWARE_ERROR
            self.stats.faults[kind] += 1
            detail = f"Hardware Error Status 0x{status:02x}" if status is not None else "Hardware Error Status unreadable"
            raise HardwareErrorFault(f"{what}: servo {servo_id} reports {kind} ({detail})", kind, servo_id, status)
        number = error & ~ALERT_BIT
        if number:
            name = ErrorNumber(number).name if number in ErrorNumber._value2member_map_ else hex(number)
            self.stats.faults["rejected"] += 1
            raise RejectedFault(f"{what}: servo {servo_id} rejected it ({name} error)", "rejected", servo_id)

    def _try_error_status(self, servo_id: int) -> int | None:
        """The servo's Hardware Error Status, read with the usual re-sends (a lossy bus must not turn
        a known fault, e.g. an overload, into one of unknown kind); None if it stays unreadable."""
        reg = self.table(servo_id)["hardware_error_status"]
        what = "read hardware_error_status"

        def once() -> list[int]:
            return self._request(servo_id, Instruction.READ, _read_params(reg.address, reg.size), reg.size, what)[1]

        try:
            data = self._retrying(what, servo_id, once)
        except CommFault as fault:
            if fault.kind == "port":
                raise
            return None
        return int(data[0]) if data else None

    # --- transactions -------------------------------------------------------------------------
    def _exchange(self, servo_id: int, instruction: int, params: list[int], n_data: int,
                  what: str) -> tuple[int, int, list[int]]:
        """Send one instruction packet to `servo_id`; return (SDK result, error byte, data) of its
        status packet, the first that `answers` it before the SDK's packet time-out. Status packets
        that do not answer it are late (counted, dropped). A time-out or a corrupt packet opens
        the late window. Raises only for a failing port."""
        port = self._port()
        self.clear_input()
        txpacket = [0] * (10 + len(params))  # header(4) ID LEN(2) INST PARAMS CRC(2)
        txpacket[PKT_ID] = servo_id
        txpacket[PKT_LENGTH_L], txpacket[PKT_LENGTH_H] = (len(params) + 3) & 0xFF, (len(params) + 3) >> 8
        txpacket[PKT_INSTRUCTION] = instruction
        txpacket[PKT_PARAMETER0: PKT_PARAMETER0 + len(params)] = params
        result = self._io(what, servo_id, lambda: self.packet.txPacket(port, txpacket))
        if result != COMM_SUCCESS:
            port.is_using = False
            return result, 0, []
        port.setPacketTimeout(status_packet_bytes(n_data))
        while True:
            rxpacket, result = self._io(what, servo_id, lambda: self.packet.rxPacket(port, False))
            if result != COMM_SUCCESS:
                self._open_late_window()
                return result, 0, []
            if answers(rxpacket, servo_id, n_data):
                return result, rxpacket[PKT_ERROR], status_data(rxpacket)
            self._count_late(rxpacket[PKT_ID], f"during {what} of servo {servo_id}")

    def _request(self, servo_id: int, instruction: int, params: list[int], n_data: int,
                 what: str) -> tuple[int, list[int]]:
        """`_exchange`, with no answer a CommFault ("lost", "corrupt"): (error byte, data)."""
        self.stats.transactions[Instruction(instruction).name.lower()] += 1
        result, error, data = self._exchange(servo_id, instruction, params, n_data, what)
        self._comm(result, servo_id, what)
        return error, data

    def ping(self, servo_id: int, retries: int | None = None) -> int:
        """The servo's model number; CommFault if it does not answer (after `retries` re-sends)."""

        def once() -> int:
            _, data = self._request(servo_id, Instruction.PING, [], 3, "ping")
            if len(data) < 2:  # an error status instead (a CRC error: the ping arrived damaged)
                self.stats.faults["corrupt"] += 1
                raise CommFault(f"ping: servo {servo_id} answered with an error status, no model number",
                                "corrupt", servo_id)
            return data[0] | data[1] << 8

        return self._retrying("ping", servo_id, once, retries)

    def try_ping(self, servo_id: int, retries: int | None = None) -> int | None:
        """The model number, or None if the servo does not answer. A dead port still raises."""
        try:
            return self.ping(servo_id, retries)
        except CommFault as fault:
            if fault.kind == "port":
                raise
            return None

    def read(self, servo_id: int, key: str, *, alert_ok: bool = False, retries: int | None = None) -> int:
        """One register by READ. `alert_ok`: a set Alert bit is not a fault (diagnostic reads);
        `retries`: re-sends after a lost or corrupt answer (default `packet_retries`)."""
        reg = self.table(servo_id)[key]
        what = f"read {key}"

        def once() -> tuple[int, list[int]]:
            return self._request(servo_id, Instruction.READ, _read_params(reg.address, reg.size), reg.size, what)

        error, data = self._retrying(what, servo_id, once, retries)
        self._status(error & ~ALERT_BIT if alert_ok else error, servo_id, what)
        return reg.decode(data)

    def write(self, servo_id: int, key: str, value: int) -> None:
        """WRITE one register; sent again if its status packet is lost (a register write is idempotent)."""
        reg = self.table(servo_id)[key]
        what = f"write {key}={value}"
        params = [reg.address & 0xFF, reg.address >> 8, *reg.encode(value)]

        def once() -> int:
            return self._request(servo_id, Instruction.WRITE, params, 0, what)[0]

        self._status(self._retrying(what, servo_id, once), servo_id, what)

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
        self.clear_input()
        what = f"sync write {key}"
        self._comm(self._io(what, None, group.txPacket), None, what)

    def sync_read(self, key: str, ids: tuple[int, ...]) -> dict[int, int]:
        """One Sync Read of `key` from several servos of one model (`sync_read_span` of one register)."""
        return {sid: values[0] for sid, values in self.sync_read_span((key,), ids).items()}

    def sync_read_span(self, keys: tuple[str, ...], ids: tuple[int, ...]) -> dict[int, tuple[int, ...]]:
        """One Sync Read of the registers `keys` (adjacent, in address order) from several servos
        of one model, so that their values are of one instant; every status packet checked.

        The answers are collected by ID as they come (the SDK's readRx, asked for one ID, throws
        away the packets of the others, so one lost answer would lose every later one too); a
        status packet that `answers` no servo still owing one is late. A servo whose answer was
        lost or corrupt is read again on its own (`read`, with its retries), after the late window.
        """
        table = self.table(ids[0])
        regs = [table[k] for k in keys]
        for a, b in zip(regs, regs[1:]):
            if b.address != a.end:
                raise ValueError(f"sync_read_span needs adjacent registers in address order, got {keys}")
        address, size = regs[0].address, regs[-1].end - regs[0].address
        group_key = (address, size, tuple(ids))
        group = self._sync_readers.get(group_key)
        port = self._port()
        if group is None:
            group = GroupSyncRead(port, self.packet, address, size)
            for sid in ids:
                group.addParam(sid)
            self._sync_readers[group_key] = group
        self.stats.transactions["sync_read"] += 1
        what = f"sync read {'+'.join(keys)}"
        self.clear_input()
        self._comm(self._io(what, None, group.txPacket), None, what)
        got: dict[int, tuple[int, list[int]]] = {}
        failed: list[int] = []
        receive = self.packet.rxPacket
        while len(got) < len(ids):
            packet, result = self._io(what, None, lambda: receive(port, False))
            if result != COMM_SUCCESS:
                failed.append(result)
                if result == COMM_RX_TIMEOUT or port.packet_timeout == 0:
                    break  # the Sync Read's time is up: whoever has not answered is re-read below
                continue  # a corrupt packet: the next servo's may be fine
            sid = packet[PKT_ID]
            if sid in ids and sid not in got and answers(packet, sid, size):
                got[sid] = (packet[PKT_ERROR], status_data(packet))
            else:
                self._count_late(sid, what)
        if failed or len(got) < len(ids):
            self._open_late_window()
        values: dict[int, tuple[int, ...]] = {}
        # A corrupt packet's ID cannot be trusted, so the missing servos take the kinds in count:
        # as many "corrupt" as corrupt packets came, the rest "lost".
        corrupt_left = sum(1 for r in failed if r != COMM_RX_TIMEOUT)
        slow = self._answered_late([sid for sid in ids if sid not in got]) if len(got) < len(ids) else {}
        for sid in ids:
            if sid not in got:
                kind = "corrupt" if corrupt_left > 0 else "lost"
                corrupt_left -= 1
                self.stats.faults[kind] += 1
                self.stats.retries[kind] += 1
                self.stats.retries_by_servo[sid] += 1
                log.debug("%s: no good answer from servo %d (%s); reading it on its own", what, sid, kind)
                # this READ is the first retry: the servo gets packet_retries in all, as for any read
                # (free where its answer came late: it is alive, as in `_retrying`)
                retries = self.config.packet_retries - (0 if slow[sid] else 1)
                values[sid] = tuple(self.read(sid, k, retries=max(0, retries)) for k in keys)
                continue
            error, data = got[sid]
            self._status(error, sid, what)
            values[sid] = tuple(r.decode(data[r.address - address:]) for r in regs)
        return values

    def read_many(self, key: str, ids: tuple[int, ...]) -> dict[int, int]:
        """`key` from each servo by its own READ (the fallback when Sync Read is not available)."""
        return {sid: self.read(sid, key) for sid in ids}

    def reboot(self, servo_id: int) -> bool:
        """Protocol 2.0 REBOOT. True if the servo acknowledged; False if no status came back.

        docs/sources.md: the first reboot can report a communication error although the servo did
        reboot, so a False here is not a failure; the caller checks with a ping afterwards.
        """
        self.stats.transactions["reboot"] += 1
        result, _, _ = self._exchange(servo_id, Instruction.REBOOT, [], 0, "reboot")
        if result != COMM_SUCCESS:
            log.info("reboot of servo %d: %s (it may have rebooted anyway)", servo_id, self.packet.getTxRxResult(result))
            return False
        return True


def _read_params(address: int, size: int) -> list[int]:
    """A READ's parameters: the address and the byte count, low byte first."""
    return [address & 0xFF, address >> 8, size & 0xFF, size >> 8]


def _close_quietly(port: PortHandler) -> None:
    try:
        if port.is_open:
            port.closePort()
    except PORT_ERRORS as exc:  # the device has gone already: nothing left to close
        log.debug("closing %s: %s", port.port_name, exc)
        port.is_open = False
