"""The virtual rig's daisy chain: ten emulated servos behind one Protocol 2.0 bus, and its clock.

`ServoChain.handle(packet)` answers one decoded instruction packet as the servos on the rig would
(status packets go out through `send`, which the pseudo-terminal's `VirtualRig` supplies):
PING (unicast and broadcast), READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, SYNC_READ and
SYNC_WRITE on both models; BULK_READ and BULK_WRITE on the XL330 only (the XL-320 stays silent to
them, as on the bus). Injected faults (hardware.virtual.faults) start on goal writes. The world's
clock advances per position poll, or with the wall clock (`realtime`); see hardware.virtual.rig.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hardware.control_table import XL320, XL330_M077, ControlTable
from hardware.protocol import BROADCAST_ID, CorruptPacket, ErrorNumber, Instruction, Packet, encode_status
from hardware.virtual.faults import ERROR_KINDS, FaultInjector
from hardware.virtual.servo import EmulatedServo
from hardware.virtual.world import N_SERVOS, VALVE_INDEX, ServoWorld
from twin.rig import RigConfig

log = logging.getLogger("hardware.virtual.rig")

REALTIME_MAX_CATCH_UP_S = 1.0


def _instruction_name(code: int) -> str:
    try:
        return Instruction(code).name
    except ValueError:
        return hex(code)


@dataclass
class RigStats:
    instructions: collections.Counter = field(default_factory=collections.Counter)
    status_packets: int = 0  # sent, late ones included
    late_packets: int = 0  # sent late (the `late` fault); one still waiting when the rig stops is not
    bytes_in: int = 0
    bytes_handled: int = 0  # of bytes_in, those whose packets are answered (what that owes is in bytes_out)
    bytes_out: int = 0
    polls: int = 0
    processing_s: float = 0.0  # time the rig thread spent handling packets (incl. physics)


class ServoChain:
    """The rig's servos on one bus: who answers, what they answer, and the world's clock."""

    def __init__(self, world: ServoWorld, rig: RigConfig, injector: FaultInjector, stats: "RigStats", *,
                 send: Callable[[EmulatedServo, bytes], None], realtime: bool, sim_dt_per_poll_s: float,
                 boot_time_s: float) -> None:
        self.world, self.rig, self.injector, self.stats, self.send = world, rig, injector, stats, send
        self.realtime, self.sim_dt_per_poll_s, self.boot_time_s = realtime, sim_dt_per_poll_s, boot_time_s
        self.servos: list[EmulatedServo] = []
        for i in range(N_SERVOS):
            table: ControlTable = XL330_M077 if i == VALVE_INDEX else XL320
            sid = rig.valve_id if i == VALVE_INDEX else rig.joint_ids[i]
            self.servos.append(EmulatedServo(table, sid, i, world))
        self._silent_until = [0.0] * N_SERVOS  # wall time until which a servo does not answer
        self._valve_history: collections.deque[tuple[float, int]] = collections.deque()
        self._record_valve()
        self._last_wall = time.monotonic()
        self._owed_s = 0.0  # realtime clock: wall time not yet simulated

    def restart_clock(self) -> None:
        """Serving (re)starts: wall time from here on is what the realtime clock catches up with."""
        self._last_wall = time.monotonic()

    def servo(self, servo_id: int) -> EmulatedServo:
        for s in self.servos:
            if s.servo_id == servo_id:
                return s
        raise KeyError(f"the virtual rig has no servo with ID {servo_id}")

    # --- time ---------------------------------------------------------------------------------
    def _record_valve(self) -> None:
        self._valve_history.append((self.world.time_s, int(self.world.valve_step())))
        horizon = self.injector.spec.encoder_delay_s + 1.0
        while len(self._valve_history) > 2 and self._valve_history[1][0] < self.world.time_s - horizon:
            self._valve_history.popleft()

    def _advance(self, duration_s: float) -> None:
        if duration_s > 0:
            self.world.advance(duration_s)
            self._record_valve()

    def _on_poll(self) -> None:
        self.stats.polls += 1
        if not self.realtime:
            self._advance(self.sim_dt_per_poll_s)

    def _catch_up(self) -> None:
        """Realtime clock: advance the world by the wall time since the last packet, in whole
        ticks of the world's control interval (ServoSim integrates 10 ms ticks), keeping the rest."""
        now = time.monotonic()
        elapsed, self._last_wall = now - self._last_wall, now
        if not self.realtime:
            return
        self._owed_s = min(self._owed_s + elapsed, REALTIME_MAX_CATCH_UP_S)
        tick = float(getattr(self.world, "control_dt_s", 0.0) or 0.0)
        step = self._owed_s if tick <= 0 else tick * int(self._owed_s / tick + 1e-9)
        if step > 0:
            self._advance(step)
            self._owed_s -= step

    def _valve_step_seen(self) -> int:
        """The encoder reading, `encoder_delay_s` of simulated time late when that fault is on."""
        delay = self.injector.spec.encoder_delay_s
        if delay <= 0:
            return int(self.world.valve_step())
        cutoff = self.world.time_s - delay
        seen = self._valve_history[0][1]
        for t, step in self._valve_history:
            if t <= cutoff + 1e-12:
                seen = step
            else:
                break
        return seen

    # --- dispatch -----------------------------------------------------------------------------
    def _alive(self, servo: EmulatedServo) -> bool:
        return time.monotonic() >= self._silent_until[servo.index]

    def _find(self, servo_id: int) -> EmulatedServo | None:
        for s in self.servos:
            if s.servo_id == servo_id and self._alive(s):
                return s
        return None

    def _refresh(self, servo: EmulatedServo) -> None:
        servo.refresh(self._valve_step_seen() if servo.index == VALVE_INDEX else None)

    def _reply(self, servo: EmulatedServo, error: int, data: bytes = b"", *, level: int = 2) -> None:
        """Send a status packet if the servo's Status Return Level asks for one (PING: level 0)."""
        if servo.status_return_level >= level:
            self.send(servo, encode_status(servo.servo_id, error | servo.status_error(), data))

    def handle(self, item: Packet | CorruptPacket) -> None:
        """One decoded packet from the host: answer it as the servos on the bus would."""
        self._catch_up()
        if isinstance(item, CorruptPacket):
            servo = self._find(item.servo_id)
            if servo is not None:
                self._reply(servo, ErrorNumber.CRC)
            return
        if item.is_status:
            return  # another device's status packet (none on this bus): ignore
        self.stats.instructions[_instruction_name(item.instruction)] += 1
        if item.servo_id == BROADCAST_ID:
            self._handle_broadcast(item)
            return
        servo = self._find(item.servo_id)
        if servo is None:
            return  # nobody with that ID (or it vanished / is booting): silence on the bus
        self._handle_unicast(servo, item)

    def _handle_unicast(self, servo: EmulatedServo, pkt: Packet) -> None:
        p = pkt.params
        inst = pkt.instruction
        if inst == Instruction.PING:
            model = servo.table.model_number
            self._reply(servo, 0, bytes([model & 0xFF, model >> 8, servo.peek("firmware_version")]), level=0)
        elif inst == Instruction.READ:
            if len(p) != 4:
                self._reply(servo, ErrorNumber.DATA_LENGTH, level=1)
                return
            address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            present = servo.table["present_position"]
            if address < present.end and address + length > present.address:
                self._on_poll()
            self._refresh(servo)
            err, data = servo.read(address, length)
            self._reply(servo, err, data, level=1)
        elif inst in (Instruction.WRITE, Instruction.REG_WRITE):
            if len(p) < 3:
                self._reply(servo, ErrorNumber.DATA_LENGTH)
                return
            address = p[0] | p[1] << 8
            fn = servo.write if inst == Instruction.WRITE else servo.reg_write
            self._reply(servo, fn(address, bytes(p[2:])))
        elif inst == Instruction.ACTION:
            self._reply(servo, servo.action())
        elif inst == Instruction.FACTORY_RESET:
            err = servo.factory_reset(p[0] if p else 0xFF)
            self._reply(servo, err)
            if not err:
                self._silent_until[servo.index] = time.monotonic() + self.boot_time_s
        elif inst == Instruction.REBOOT:
            self._reboot(servo, reply=True)
        else:
            self._reply(servo, ErrorNumber.INSTRUCTION)

    def _reboot(self, servo: EmulatedServo, reply: bool) -> None:
        servo.reboots_received += 1
        silent = self.injector.spec.first_reboot_silent and servo.reboots_received == 1
        if reply and not silent:
            self._reply(servo, ErrorNumber.NONE)
        servo.boot()
        self._silent_until[servo.index] = time.monotonic() + self.boot_time_s
        log.info("virtual servo %d rebooted%s", servo.servo_id, " (no status: first reboot)" if silent else "")

    def _handle_broadcast(self, pkt: Packet) -> None:
        p = pkt.params
        inst = pkt.instruction
        alive = sorted((s for s in self.servos if self._alive(s)), key=lambda s: s.servo_id)
        if inst == Instruction.PING:
            for s in alive:
                model = s.table.model_number
                self._reply(s, 0, bytes([model & 0xFF, model >> 8, s.peek("firmware_version")]), level=0)
        elif inst == Instruction.SYNC_WRITE and len(p) >= 4:
            address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            chunks = [(p[i], bytes(p[i + 1 : i + 1 + length])) for i in range(4, len(p) - length, 1 + length)]
            joint_ids = set(self.rig.joint_ids)
            if address == XL320["goal_position"].address and any(sid in joint_ids for sid, _ in chunks):
                self._start_faults(self.injector.on_goal_write())
            for sid, data in chunks:
                servo = self._find(sid)
                if servo is not None and len(data) == length:
                    servo.write(address, data)
        elif inst == Instruction.SYNC_READ and len(p) >= 4:
            address, length = p[0] | p[1] << 8, p[2] | p[3] << 8
            first = self._find(p[4]) if len(p) > 4 else None
            present = first.table["present_position"] if first is not None else None
            if present is None or (address < present.end and address + length > present.address):
                self._on_poll()  # a position poll (a Sync Read of loads alone does not move the clock)
            for sid in p[4:]:
                servo = self._find(sid)
                if servo is not None:
                    self._refresh(servo)
                    err, data = servo.read(address, length)
                    self._reply(servo, err, data, level=1)
        elif inst == Instruction.BULK_READ:
            polled = False
            for i in range(0, len(p) - 4, 5):
                servo = self._find(p[i])
                if servo is None or servo.table is XL320:
                    continue  # the XL-320 does not support Bulk Read
                if not polled:
                    self._on_poll()
                    polled = True
                self._refresh(servo)
                err, data = servo.read(p[i + 1] | p[i + 2] << 8, p[i + 3] | p[i + 4] << 8)
                self._reply(servo, err, data, level=1)
        elif inst == Instruction.BULK_WRITE:
            i = 0
            while i + 5 <= len(p):
                sid, address, length = p[i], p[i + 1] | p[i + 2] << 8, p[i + 3] | p[i + 4] << 8
                servo = self._find(sid)
                if servo is not None and servo.table is not XL320:
                    servo.write(address, bytes(p[i + 5 : i + 5 + length]))
                i += 5 + length
        elif inst == Instruction.WRITE and len(p) >= 3:
            for s in alive:
                s.write(p[0] | p[1] << 8, bytes(p[2:]))
        elif inst == Instruction.REG_WRITE and len(p) >= 3:
            for s in alive:
                s.reg_write(p[0] | p[1] << 8, bytes(p[2:]))
        elif inst == Instruction.ACTION:
            for s in alive:
                s.action()
        elif inst == Instruction.REBOOT:
            for s in alive:
                self._reboot(s, reply=False)
        # Anything else broadcast (Fast Sync/Bulk Read, Factory Reset to all): no servo answers.

    def _start_faults(self, starting: list) -> None:
        for s in starting:
            try:
                servo = self.servo(s.servo_id)
            except KeyError:
                log.warning("fault spec names servo %d, which is not on this rig", s.servo_id)
                continue
            if s.kind in ERROR_KINDS:
                servo.raise_hardware_error(s.kind)
            elif s.kind == "vanish":
                self._silent_until[servo.index] = max(self._silent_until[servo.index], time.monotonic() + s.duration_s)
                log.info("virtual servo %d vanishes for %.2f s", servo.servo_id, s.duration_s)
