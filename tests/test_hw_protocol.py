"""Protocol 2.0 packets against the e-Manual's worked examples, and against dynamixel_sdk's own
encoder (byte stuffing and CRC), so the virtual rig's firmware and the SDK agree byte for byte."""

import random

import pytest
from dynamixel_sdk import PacketHandler

from hardware.protocol import (
    BROADCAST_ID,
    CorruptPacket,
    Instruction,
    Packet,
    PacketDecoder,
    crc16,
    decode_packet,
    encode_packet,
    encode_status,
    stuff,
    unstuff,
)


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# (description, servo id, instruction, params, expected bytes) - e-Manual "Protocol 2.0" examples.
WORKED_EXAMPLES = [
    ("ping ID 1", 1, Instruction.PING, "", "FF FF FD 00 01 03 00 01 19 4E"),
    ("broadcast ping", BROADCAST_ID, Instruction.PING, "", "FF FF FD 00 FE 03 00 01 31 42"),
    ("read present position", 1, Instruction.READ, "84 00 04 00", "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"),
    ("write goal 512", 1, Instruction.WRITE, "74 00 00 02 00 00", "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89"),
    ("reg write", 1, Instruction.REG_WRITE, "68 00 C8 00 00 00", "FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E"),
    ("action", 1, Instruction.ACTION, "", "FF FF FD 00 01 03 00 05 02 CE"),
    ("factory reset", 1, Instruction.FACTORY_RESET, "01", "FF FF FD 00 01 04 00 06 01 A1 E6"),
    ("reboot", 1, Instruction.REBOOT, "", "FF FF FD 00 01 03 00 08 2F 4E"),
    ("clear", 1, Instruction.CLEAR, "01 44 58 4C 22", "FF FF FD 00 01 08 00 10 01 44 58 4C 22 B1 DC"),
    ("sync read", BROADCAST_ID, Instruction.SYNC_READ, "84 00 04 00 01 02", "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA"),
    (
        "sync write",
        BROADCAST_ID,
        Instruction.SYNC_WRITE,
        "74 00 04 00 01 96 00 00 00 02 AA 00 00 00",
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
    ),
    (
        "bulk read",
        BROADCAST_ID,
        Instruction.BULK_READ,
        "01 90 00 02 00 02 92 00 01 00",
        "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
    ),
]

STATUS_EXAMPLES = [
    ("ping status ID 1", 1, 0, "06 04 26", "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D"),
    ("ping status ID 2", 2, 0, "06 04 26", "FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D"),
    ("read status", 1, 0, "A6 00 00 00", "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0"),
    ("sync read status ID 2", 2, 0, "1F 08 00 00", "FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE"),
    ("write status", 1, 0, "", "FF FF FD 00 01 04 00 55 00 A1 0C"),
    ("bulk read status ID 1", 1, 0, "77 00", "FF FF FD 00 01 06 00 55 00 77 00 C3 69"),
    ("bulk read status ID 2", 2, 0, "24", "FF FF FD 00 02 05 00 55 00 24 8B A9"),
]


@pytest.mark.parametrize("name,sid,inst,params,expected", WORKED_EXAMPLES, ids=[e[0] for e in WORKED_EXAMPLES])
def test_instruction_packets_match_the_manual(name, sid, inst, params, expected):
    raw = encode_packet(sid, inst, h(params))
    assert raw == h(expected)
    pkt = decode_packet(raw)
    assert (pkt.servo_id, pkt.instruction, pkt.params) == (sid, inst, h(params))


@pytest.mark.parametrize("name,sid,err,params,expected", STATUS_EXAMPLES, ids=[e[0] for e in STATUS_EXAMPLES])
def test_status_packets_match_the_manual(name, sid, err, params, expected):
    raw = encode_status(sid, err, h(params))
    assert raw == h(expected)
    pkt = decode_packet(raw)
    assert pkt.is_status and pkt.error == err and pkt.data == h(params)


def test_crc_of_the_ping_example():
    assert crc16(h("FF FF FD 00 01 03 00 01")) == 0x4E19


def test_byte_stuffing_inserts_and_removes_fd():
    body = h("03 FF FF FD 01 FF FF FD FD 02")
    stuffed = stuff(body)
    assert stuffed == h("03 FF FF FD FD 01 FF FF FD FD FD 02")
    assert unstuff(stuffed) == body


def test_stuffed_packet_length_and_crc_cover_the_stuffed_bytes():
    params = h("1E 00 FF FF FD 00")  # a write whose data contains the header pattern
    raw = encode_packet(3, Instruction.WRITE, params)
    length = raw[5] | raw[6] << 8
    assert length == 1 + len(params) + 1 + 2  # instruction + params + one stuffing byte + CRC
    assert raw[7:-2] == stuff(bytes([Instruction.WRITE]) + params)
    assert crc16(raw[:-2]) == raw[-2] | raw[-1] << 8
    assert decode_packet(raw).params == params


def _sdk_stuffed(servo_id: int, instruction: int, params: bytes) -> bytes:
    """dynamixel_sdk's own byte stuffing (PacketHandler.addStuffing) of a packet, without its CRC.

    Note: the SDK 4.1's txPacket discards addStuffing's result when the packet grows, so an
    instruction that needs stuffing leaves it unstuffed. None of the backend's instructions do:
    XL-320 values are <= 1023 and the XL330 goal would have to be near -131,073 steps.
    """
    length = len(params) + 3
    tx = [0xFF, 0xFF, 0xFD, 0x00, servo_id, length & 0xFF, length >> 8, instruction, *params, 0, 0]
    return bytes(PacketHandler(2.0).addStuffing(tx))[:-2]


def test_stuffing_agrees_with_dynamixel_sdk_on_random_packets():
    rng = random.Random(1)
    patterns = [b"\xff\xff\xfd", b"\xff\xff\xfd\xfd", b"\xff\xfd", b"\xff\xff\xff\xfd"]
    stuffed_seen = 0
    for _ in range(300):
        params = bytearray()
        for _ in range(rng.randrange(0, 8)):
            params += rng.choice(patterns) if rng.random() < 0.4 else bytes([rng.randrange(256)])
        sid = rng.randrange(0, 253)
        inst = rng.choice([Instruction.WRITE, Instruction.SYNC_WRITE, Instruction.READ])
        ours = encode_packet(sid, inst, bytes(params))
        assert ours[:-2] == _sdk_stuffed(sid, inst, bytes(params)), params.hex(" ")
        assert decode_packet(ours).params == bytes(params)
        stuffed_seen += len(ours) != 10 + len(params)
    assert stuffed_seen > 50  # the patterns did exercise the stuffing


def test_decoder_handles_split_input_garbage_and_bad_crc():
    a = encode_status(1, 0, h("A6 00"))
    b = encode_status(2, 0x80, h("01 02"))
    bad = bytearray(encode_status(3, 0, h("05")))
    bad[-1] ^= 0xFF
    stream = b"\x00\xff\x12" + a + bytes(bad) + b
    dec = PacketDecoder()
    out = []
    for i in range(0, len(stream), 3):  # arrive in small pieces
        out += dec.feed(stream[i : i + 3])
    assert [type(o) for o in out] == [Packet, CorruptPacket, Packet]
    assert out[0].servo_id == 1 and out[0].data == h("A6 00")
    assert out[1].servo_id == 3
    assert out[2].error == 0x80 and out[2].data == h("01 02")
    assert dec.pending_bytes == 0


def test_bad_ids_are_refused():
    with pytest.raises(ValueError):
        encode_packet(0xFD, Instruction.PING)
    with pytest.raises(ValueError):
        decode_packet(b"\x01\x02")
