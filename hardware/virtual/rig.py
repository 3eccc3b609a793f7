"""The virtual rig: 9 XL-320s and one XL330-M077 answering Dynamixel Protocol 2.0 on a pseudo-terminal.

`VirtualRig.start()` opens a pty, sets it to raw mode (no byte is translated, no echo) and serves
it from a thread; any serial client, `dynamixel_sdk`'s PortHandler included, opens the returned
device path (e.g. /dev/pts/3) as if it were the U2D2 on /dev/ttyUSB0. Behind the servos'
emulated firmware (hardware.virtual.servo) a `ServoWorld` moves: the MuJoCo twin by default.

Instructions: PING (unicast and broadcast), READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT,
SYNC_READ and SYNC_WRITE on both models; BULK_READ and BULK_WRITE on the XL330 only (the XL-320
does not support them: ROBOTIS's DynamixelSDK bulk_read_write example says so), so an XL-320
stays silent to them as it would on the bus. Unknown instructions to one servo get an Instruction
Error status; an instruction with a bad CRC gets a CRC Error status. Status Return Level and the
Return Delay Time register are honoured (the delay only where bus timing is emulated).

Clock. The rig's own timeouts (the backend's 2 s step timeout, the SDK's packet timeouts) are wall
time; the simulation's time is decoupled from it so that tests are fast:

- default, "lockstep": the world advances by `sim_dt_per_poll_s` (0.1 s) of simulated time each
  time the host polls positions, i.e. at every SYNC_READ and every READ that covers a Present
  Position register (a Sync Read of another register, such as the loads, does not count), and not
  at all in between. The host's `poll_interval_s` sleep (10 ms) thus
  stands for 100 ms of servo motion: a 2 s move converges in ~20 polls, ~0.3 s of wall time, and
  a 50-step episode takes seconds. The same packet sequence gives the same trajectory, so seeded
  fault runs reproduce. (Coarser polls only make a step end up to one poll later than on the
  rig; the physics still integrates at its own time step.)
- `realtime=True` (`--realtime`): before each packet the world catches up with the wall time
  elapsed since the previous one (capped at 1 s per packet), and status packets are delayed by
  each servo's Return Delay Time plus their time on a wire at the configured baud rate.

Wall-clock items stay wall clock in both modes: a servo's boot after REBOOT (`boot_time_s`) and
the `vanish` fault's duration.
"""

from __future__ import annotations

import collections
import errno
import logging
import os
import select
import termios
import threading
import time
import tty
from dataclasses import dataclass, field

from hardware.control_table import XL320, XL330_M077, ControlTable
from hardware.protocol import (
    BROADCAST_ID,
    CorruptPacket,
    ErrorNumber,
    Instruction,
    Packet,
    PacketDecoder,
    encode_status,
    wire_time_s,
)
from hardware.virtual.faults import ERROR_KINDS, FaultInjector, FaultSpec
from hardware.virtual.servo import EmulatedServo
from hardware.virtual.world import N_SERVOS, VALVE_INDEX, KinematicWorld, ServoWorld
from twin.rig import RigConfig

log = logging.getLogger(__name__)

DEFAULT_SIM_DT_PER_POLL_S = 0.1
DEFAULT_BOOT_TIME_S = 0.05  # wall seconds a servo stays silent after a REBOOT
REALTIME_MAX_CATCH_UP_S = 1.0
WRITE_STALL_TIMEOUT_S = 0.2  # a client that stops reading: drop what it does not take


def make_world(kind: str = "mujoco", rig: RigConfig | None = None, params: object = None) -> ServoWorld:
    """The world behind the servos: "mujoco" (the twin's ServoSim, with an optional parameter
    overlay, twin.sim.overlay) or "kinematic" (no contacts)."""
    if kind == "kinematic":
        if params:
            raise ValueError("a parameter overlay (--params) needs the mujoco world; the kinematic one has no physics")
        return KinematicWorld(rig)
    if kind == "mujoco":
        from hardware.virtual.simworld import ServoSimWorld

        return ServoSimWorld(rig, params=params)
    raise ValueError(f"unknown virtual rig world {kind!r}; valid: mujoco, kinematic")


def _instruction_name(code: int) -> str:
    try:
        return Instruction(code).name
    except ValueError:
        return hex(code)


@dataclass
class RigStats:
    instructions: collections.Counter = field(default_factory=collections.Counter)
    status_packets: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    polls: int = 0
    processing_s: float = 0.0  # time the rig thread spent handling packets (incl. physics)


class VirtualRig:
    """Serve the rig's servos on a pseudo-terminal. Use as a context manager or start()/stop()."""

    def __init__(
        self,
        world: ServoWorld | None = None,
        rig: RigConfig | None = None,
        faults: FaultSpec | str | None = None,
        *,
        realtime: bool = False,
        sim_dt_per_poll_s: float = DEFAULT_SIM_DT_PER_POLL_S,
        boot_time_s: float = DEFAULT_BOOT_TIME_S,
        baudrate: int = 1_000_000,
    ) -> None:
        if not sim_dt_per_poll_s > 0:
            raise ValueError(f"sim_dt_per_poll_s must be > 0 seconds, got {sim_dt_per_poll_s}")
        self.rig = rig or RigConfig()
        self.world = world if world is not None else make_world("mujoco", self.rig)
        self.injector = FaultInjector(faults, self.rig.joint_ids)
        known = (*self.rig.joint_ids, self.rig.valve_id)
        for s in self.injector.spec.scheduled:
            if s.servo_id not in known:
                raise ValueError(
                    f"fault spec item {s.kind}={s.servo_id}@{s.at_write} names servo {s.servo_id}, which this rig "
                    f"does not have: its joints are IDs {', '.join(map(str, self.rig.joint_ids))} and its valve "
                    f"encoder is ID {self.rig.valve_id}"
                )
        self.realtime = bool(realtime)
        self.sim_dt_per_poll_s = float(sim_dt_per_poll_s)
        self.boot_time_s = float(boot_time_s)
        self.baudrate = int(baudrate)
        self.stats = RigStats()
        self.servos: list[EmulatedServo] = []
        for i in range(N_SERVOS):
            table: ControlTable = XL330_M077 if i == VALVE_INDEX else XL320
            sid = self.rig.valve_id if i == VALVE_INDEX else self.rig.joint_ids[i]
            self.servos.append(EmulatedServo(table, sid, i, self.world))
        self._silent_until = [0.0] * N_SERVOS  # wall time until which a servo does not answer
        self._valve_history: collections.deque[tuple[float, int]] = collections.deque()
        self._record_valve()
        self._decoder = PacketDecoder()
        self._master: int | None = None
        self._slave: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_wall = time.monotonic()
        self._owed_s = 0.0  # realtime clock: wall time not yet simulated
        self.port: str | None = None
        self.error: BaseException | None = None  # an exception that stopped the serving thread

    # --- life cycle ---------------------------------------------------------------------------
    def start(self) -> str:
        """Open the pseudo-terminal and start serving; return its device path."""
        if self._thread is not None:
            raise RuntimeError("the virtual rig is already running")
        master, slave = os.openpty()
        # Raw mode on the slave side (the side clients open): no echo, no CR/LF translation,
        # 8-bit clean. dynamixel_sdk's PortHandler (pyserial) sets raw mode again and the baud
        # rate with tcsetattr, which a pty accepts for any standard rate.
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._wake_r, self._wake_w = os.pipe()
        self.port = os.ttyname(slave)
        self._stop.clear()
        self._last_wall = time.monotonic()
        self._thread = threading.Thread(target=self._serve, name=f"virtual-rig {self.port}", daemon=True)
        self._thread.start()
        log.info("virtual rig serving on %s", self.port)
        return self.port

    def stop(self) -> None:
        """Stop serving and close every file descriptor (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            try:
                os.write(self._wake_w, b"x")  # type: ignore[arg-type]
            except OSError:
                pass
            thread.join(timeout=5.0)
            if thread.is_alive():
                raise RuntimeError("the virtual rig's serving thread did not stop")
        for name in ("_master", "_slave", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, None)

    def __enter__(self) -> "VirtualRig":
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def servo(self, servo_id: int) -> EmulatedServo:
        for s in self.servos:
            if s.servo_id == servo_id:
                return s
        raise KeyError(f"the virtual rig has no servo with ID {servo_id}")

    # --- serving ------------------------------------------------------------------------------
    def _serve(self) -> None:
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
                if self._wake_r in ready or self._stop.is_set():
                    break
                if self._master not in ready:
                    continue
                try:
                    data = os.read(self._master, 4096)  # type: ignore[arg-type]
                except BlockingIOError:
                    continue
                except OSError as exc:
                    if exc.errno == errno.EIO:  # no client has the slave open (we hold it, so rare)
                        time.sleep(0.01)
                        continue
                    raise
                if not data:
                    continue
                t0 = time.perf_counter()
                self.stats.bytes_in += len(data)
                for item in self._decoder.feed(data):
                    try:
                        self._handle(item)
                    except Exception:  # one bad packet must not take the bus down
                        log.exception("virtual rig: error handling %r", item)
                self.stats.processing_s += time.perf_counter() - t0
        except BaseException as exc:  # keep the reason; the client will see silence
            self.error = exc
            log.exception("virtual rig stopped by an error")

    def _send(self, servo: EmulatedServo, packet: bytes) -> None:
        fault = self.injector.packet_fault(servo.servo_id)
        if fault == "drop":
            return
        if fault == "crc":
            packet = packet[:-2] + bytes([packet[-2] ^ 0xFF, packet[-1] ^ 0x5A])
        if self.realtime:
            time.sleep(servo.return_delay_s + wire_time_s(len(packet), self.baudrate))
        self.stats.status_packets += 1
        self._write(packet)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + WRITE_STALL_TIMEOUT_S
        while view:
            try:
                n = os.write(self._master, view)  # type: ignore[arg-type]
                view = view[n:]
                self.stats.bytes_out += n
            except BlockingIOError:
                if time.monotonic() > deadline:
                    log.debug("virtual rig: client not reading; dropped %d bytes", len(view))
                    return
                select.select([], [self._master], [], 0.01)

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
            self._send(servo, encode_status(servo.servo_id, error | servo.status_error(), data))

    def _handle(self, item: Packet | CorruptPacket) -> None:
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
