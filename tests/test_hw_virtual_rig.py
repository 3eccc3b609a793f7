"""The virtual rig's firmware as dynamixel_sdk sees it: instructions, access rights, EEPROM lock,
status return level, reboot and the models' supported instructions.

These tests are about what the firmware answers, and whether it answers, not how soon: each call
is one SDK transaction, without the bus's retries. So the port (`RigPort`) takes a packet for lost
only on the rig's word: once the rig has handled every byte sent to it, and every byte it wrote has
been read, and none is left. The SDK's 34 ms are a U2D2's; the rig's thread, on a loaded machine,
can wait 0.1 s for a CPU (docs/rig.md), and a test of its firmware must not fail for that.
"""

import time

import pytest
from dynamixel_sdk import (
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupSyncRead,
    PacketHandler,
)

from hardware.bus import BusPort
from hardware.control_table import XL320, XL330_M077
from hardware.protocol import ErrorNumber, Instruction, encode_packet
from hardware.virtual.rig import VirtualRig
from hardware.virtual.world import KinematicWorld


RIG_WORD_TIMEOUT_S = 30.0  # a rig that has not handled what it was sent by then is broken


class RigPort(BusPort):
    """The bus's port to a rig in this process, whose packet time-out is the rig's word (above)."""

    def __init__(self, rig: VirtualRig) -> None:
        super().__init__(rig.port)
        self.rig, self.sent, self.received = rig, 0, 0

    def writePort(self, packet):  # noqa: N802 - the SDK's names
        n = super().writePort(packet)
        self.sent += n
        return n

    def readPort(self, length):  # noqa: N802
        data = super().readPort(length)
        self.received += len(data)
        return data

    def clearPort(self):  # noqa: N802 - read out, not flushed, so that every byte is counted
        while self.getBytesAvailable():
            self.readPort(self.getBytesAvailable())

    def isPacketTimeout(self):  # noqa: N802
        if not super().isPacketTimeout():
            return False
        deadline = time.monotonic() + RIG_WORD_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.getBytesAvailable():
                return False  # an answer is here after all: the SDK reads it
            stats = self.rig.stats
            if stats.bytes_handled >= self.sent and stats.bytes_out <= self.received:
                return True  # the rig has answered all it will, and all of that was read: silence
            time.sleep(0.001)
        raise AssertionError(f"the virtual rig did not handle its {self.sent} bytes in {RIG_WORD_TIMEOUT_S} s")


@pytest.fixture(params=["mujoco", "kinematic"])
def bus(request):
    world = KinematicWorld() if request.param == "kinematic" else None
    with VirtualRig(world) as rig:
        port = RigPort(rig)
        assert port.openPort() and port.setBaudRate(1_000_000)  # termios on a pty works
        yield rig, port, PacketHandler(2.0)
        port.closePort()


def test_ping_reports_each_model(bus):
    rig, port, ph = bus
    assert ph.ping(port, 1)[:2] == (XL320.model_number, COMM_SUCCESS)
    assert ph.ping(port, 10)[:2] == (XL330_M077.model_number, COMM_SUCCESS)
    assert ph.ping(port, 42)[1] == COMM_RX_TIMEOUT
    found, result = ph.broadcastPing(port)
    assert result == COMM_SUCCESS and sorted(found) == list(range(1, 11))


def test_access_rights_ranges_and_the_eeprom_lock(bus):
    rig, port, ph = bus
    assert ph.write2ByteTxRx(port, 1, XL320["present_position"].address, 5) == (COMM_SUCCESS, ErrorNumber.ACCESS)
    assert ph.write2ByteTxRx(port, 1, XL320["goal_position"].address, 2000) == (COMM_SUCCESS, ErrorNumber.DATA_RANGE)
    assert ph.write1ByteTxRx(port, 1, XL320["goal_position"].address, 7) == (COMM_SUCCESS, ErrorNumber.DATA_LENGTH)
    assert ph.write1ByteTxRx(port, 1, 20, 0) == (COMM_SUCCESS, ErrorNumber.ACCESS)  # an undefined address
    # EEPROM writes only with torque off (e-Manual: ROM lock).
    assert ph.write1ByteTxRx(port, 2, XL320["torque_enable"].address, 1) == (COMM_SUCCESS, 0)
    assert ph.write2ByteTxRx(port, 2, XL320["max_position_limit"].address, 600) == (COMM_SUCCESS, ErrorNumber.ACCESS)
    assert ph.write1ByteTxRx(port, 2, XL320["torque_enable"].address, 0) == (COMM_SUCCESS, 0)
    assert ph.write2ByteTxRx(port, 2, XL320["max_position_limit"].address, 600) == (COMM_SUCCESS, 0)
    # ... and the angle limit then bounds the goal.
    assert ph.write2ByteTxRx(port, 2, XL320["goal_position"].address, 700) == (COMM_SUCCESS, ErrorNumber.DATA_LIMIT)
    assert ph.read2ByteTxRx(port, 2, XL320["max_position_limit"].address) == (600, COMM_SUCCESS, 0)


def test_reboot_restores_ram_keeps_eeprom_and_the_first_one_is_silent(bus):
    rig, port, ph = bus
    assert ph.write1ByteTxRx(port, 3, XL320["led"].address, 5) == (COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 3, XL320["return_delay_time"].address, 0) == (COMM_SUCCESS, 0)
    assert ph.reboot(port, 3)[0] == COMM_RX_TIMEOUT  # docs/sources.md: the first reboot reports no status...
    deadline = time.monotonic() + 10 * rig.boot_time_s + 5  # a booting servo answers nothing
    while (led := ph.read1ByteTxRx(port, 3, XL320["led"].address))[1] != COMM_SUCCESS and time.monotonic() < deadline:
        pass
    assert led[:2] == (0, COMM_SUCCESS)  # ...but it rebooted
    assert ph.read1ByteTxRx(port, 3, XL320["return_delay_time"].address)[:2] == (0, COMM_SUCCESS)
    assert ph.reboot(port, 3) == (COMM_SUCCESS, 0)  # later reboots answer


def test_an_overloaded_servo_sets_the_alert_bit_and_ignores_goals(bus):
    rig, port, ph = bus
    rig.servo(4).raise_hardware_error("overload")
    value, result, error = ph.read1ByteTxRx(port, 4, XL320["hardware_error_status"].address)
    assert (value, result, error) == (1, COMM_SUCCESS, 0x80)
    assert ph.read2ByteTxRx(port, 4, XL320["torque_limit"].address)[0] == 0  # Alarm Shutdown
    before = rig.servo(4).peek("goal_position")
    assert ph.write2ByteTxRx(port, 4, XL320["goal_position"].address, before + 50)[1] == 0x80
    assert rig.servo(4).peek("goal_position") == before


def test_status_return_level_and_reg_write_action(bus):
    rig, port, ph = bus
    assert ph.write1ByteTxOnly(port, 5, XL320["status_return_level"].address, 1) == COMM_SUCCESS
    # Level 1: READ and PING answer, WRITE does not.
    assert ph.write1ByteTxRx(port, 5, XL320["led"].address, 2)[0] == COMM_RX_TIMEOUT
    assert ph.read1ByteTxRx(port, 5, XL320["led"].address)[:2] == (2, COMM_SUCCESS)
    assert ph.regWriteTxRx(port, 6, XL320["led"].address, 1, [4]) == (COMM_SUCCESS, 0)
    assert ph.read1ByteTxRx(port, 6, XL320["led"].address)[0] == 0
    # Broadcast ACTION (no status). A unicast one does get a status, which the SDK never reads:
    # it relies on the next clearPort to drop it, a race on any bus.
    assert ph.action(port, 0xFE) == COMM_SUCCESS
    assert ph.read1ByteTxRx(port, 6, XL320["registered_instruction"].address)[0] == 0
    assert ph.read1ByteTxRx(port, 6, XL320["led"].address)[0] == 4


def test_sync_read_on_both_models_and_bulk_read_only_on_the_xl330(bus):
    rig, port, ph = bus
    group = GroupSyncRead(port, ph, XL320["present_position"].address, 2)
    for sid in range(1, 10):
        group.addParam(sid)
    assert group.txRxPacket() == COMM_SUCCESS
    assert [group.getData(s, 37, 2) for s in (1, 4, 7)] == [rig.servo(s).peek("present_position") for s in (1, 4, 7)]
    bulk = GroupBulkRead(port, ph)
    bulk.addParam(10, XL330_M077["present_position"].address, 4)
    assert bulk.txRxPacket() == COMM_SUCCESS
    assert bulk.getData(10, 132, 4) == rig.servo(10).peek("present_position")
    bulk = GroupBulkRead(port, ph)
    bulk.addParam(1, XL320["present_position"].address, 2)
    assert bulk.txRxPacket() == COMM_RX_TIMEOUT  # the XL-320 does not support Bulk Read


def test_unknown_instruction_and_bad_crc_get_error_statuses(bus):
    rig, port, ph = bus
    raw = encode_packet(2, 0x77)  # no such instruction
    port.writePort(raw)
    port.setPacketTimeout(11)
    rx, result = ph.rxPacket(port, False)
    assert result == COMM_SUCCESS and rx[8] == ErrorNumber.INSTRUCTION
    bad = bytearray(encode_packet(2, Instruction.PING))
    bad[-1] ^= 0x55
    port.writePort(bytes(bad))
    port.setPacketTimeout(11)
    rx, result = ph.rxPacket(port, False)
    assert result == COMM_SUCCESS and rx[4] == 2 and rx[8] == ErrorNumber.CRC
