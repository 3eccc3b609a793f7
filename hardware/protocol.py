"""Dynamixel Protocol 2.0 packets: CRC-16, byte stuffing, encoding and a streaming decoder.

This is the servo side of the wire (the virtual rig's firmware) and the reference the tests hold
`dynamixel_sdk` against; the real backend itself talks through `dynamixel_sdk`.

Source: ROBOTIS e-Manual, "Protocol 2.0" (docs/en/dxl/protocol2) and "CRC Calculation":

    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM... | CRC_L CRC_H

LEN counts INST, the (stuffed) parameters and the two CRC bytes. A status packet is the same
with INST = 0x55 and the error byte as its first parameter. Byte stuffing: wherever FF FF FD
appears from INST to the last parameter, an extra FD follows it. LEN and the CRC are computed
over the stuffed bytes. The CRC is CRC-16 with polynomial 0x8005, initial value 0, no
reflection, no final XOR (CRC-16/BUYPASS), sent low byte first.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 252
MIN_PACKET_BYTES = 10  # header(4) + id + len(2) + inst + crc(2)
MAX_LENGTH_FIELD = 1024  # what dynamixel_sdk accepts (RXPACKET_MAX_LEN)
ALERT_BIT = 0x80  # status error byte bit 7: check the Hardware Error Status register


class Instruction(enum.IntEnum):
    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A


class ErrorNumber(enum.IntEnum):
    """Status packet error numbers (bits 0..6 of the error byte)."""

    NONE = 0x00
    RESULT_FAIL = 0x01
    INSTRUCTION = 0x02
    CRC = 0x03
    DATA_RANGE = 0x04
    DATA_LENGTH = 0x05
    DATA_LIMIT = 0x06
    ACCESS = 0x07


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    """CRC-16 (poly 0x8005, init 0) over `data`, as Protocol 2.0 computes it."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes | bytearray) -> bytes:
    """Insert an FD after every FF FF FD in `body` (instruction + parameters)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    """Remove the FD that follows every FF FF FD (the inverse of `stuff`)."""
    out = bytearray()
    i = 0
    while i < len(body):
        b = body[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            if i + 1 < len(body) and body[i + 1] == 0xFD:
                i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def encode_packet(servo_id: int, instruction: int, params: bytes | bytearray = b"") -> bytes:
    """A complete packet: header, ID, length, stuffed instruction + parameters, CRC."""
    if not 0 <= servo_id <= 0xFE or servo_id == 0xFD:
        raise ValueError(f"packet ID must be 0..252 or 254 (broadcast), got {servo_id}")
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes([servo_id, length & 0xFF, length >> 8])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def encode_status(servo_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """A status packet: instruction 0x55, the error byte, then the parameters."""
    return encode_packet(servo_id, Instruction.STATUS, bytes([error & 0xFF]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    """A decoded packet (parameters unstuffed). For status packets `error` is the first byte."""

    servo_id: int
    instruction: int
    params: bytes
    raw: bytes  # the bytes as they were on the wire

    @property
    def is_status(self) -> bool:
        return self.instruction == Instruction.STATUS

    @property
    def error(self) -> int:
        if not self.is_status:
            raise ValueError("only status packets carry an error byte")
        return self.params[0]

    @property
    def data(self) -> bytes:
        """Status packets: the parameters after the error byte; instructions: all parameters."""
        return self.params[1:] if self.is_status else self.params


@dataclass(frozen=True)
class CorruptPacket:
    """A packet whose CRC did not match (the servo answers a unicast one with a CRC error)."""

    servo_id: int
    raw: bytes


class PacketDecoder:
    """Feed bytes as they arrive; get whole packets (or CRC failures) out, in order.

    Bytes before a header are discarded; a header followed by an implausible length is skipped
    byte by byte, as the SDK does, so the decoder resynchronises on the next header.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet | CorruptPacket]:
        self._buf.extend(data)
        out: list[Packet | CorruptPacket] = []
        while True:
            start = self._buf.find(HEADER[:3])
            if start < 0:
                # keep a possible partial header at the end
                keep = 2 if self._buf.endswith(b"\xff\xff") else 1 if self._buf.endswith(b"\xff") else 0
                del self._buf[: len(self._buf) - keep]
                return out
            if start:
                del self._buf[:start]
            if len(self._buf) < 7:
                return out
            length = self._buf[5] | (self._buf[6] << 8)
            if self._buf[3] != 0x00 or self._buf[4] in (0xFD, 0xFF) or length < 3 or length > MAX_LENGTH_FIELD:
                del self._buf[0]  # not a real header (e.g. stuffed FF FF FD FD): resync
                continue
            total = 7 + length
            if len(self._buf) < total:
                return out
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            crc = raw[-2] | (raw[-1] << 8)
            if crc16(raw[:-2]) != crc:
                out.append(CorruptPacket(raw[4], raw))
                continue
            body = unstuff(raw[7:-2])
            out.append(Packet(raw[4], body[0], body[1:], raw))

    def clear(self) -> None:
        self._buf.clear()

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)


def decode_packet(raw: bytes) -> Packet:
    """Decode exactly one complete packet; raise ValueError if it is not one."""
    items = PacketDecoder().feed(raw)
    if len(items) != 1 or not isinstance(items[0], Packet):
        raise ValueError(f"not one valid Protocol 2.0 packet: {raw.hex(' ')}")
    return items[0]


def wire_time_s(n_bytes: int, baudrate: int) -> float:
    """Seconds `n_bytes` take on the wire: 8N1 framing is 10 bits per byte."""
    return n_bytes * 10.0 / baudrate


# Sizes of the packets of one control round trip (used by the benchmark and the docs).
def status_packet_bytes(n_data: int) -> int:
    """Unstuffed status packet size with `n_data` data bytes: header(4) id len(2) inst err crc(2)."""
    return 11 + n_data


def sync_write_bytes(n_servos: int, data_length: int) -> int:
    return 14 + n_servos * (1 + data_length)


def sync_read_bytes(n_servos: int) -> int:
    return 14 + n_servos


def read_bytes() -> int:
    return 14
