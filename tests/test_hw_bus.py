"""The bus client against the virtual rig: every status packet paired with its request, a late
one counted and dropped, and a wait for an answer that leaves the CPU (and the GIL) to others and
is not cut short by a stall of its own process; the garbage collector kept from stopping the rig."""

import gc
import sys
import time

import pytest

from hardware.bus import CommFault, DynamixelBus, HardwareErrorFault
from hardware.config import DEFAULT_LATE_WINDOW_MS, SDK_TIMEOUT_SLACK_MS, BusConfig
from hardware.control_table import XL320, XL330_M077
from hardware.virtual.faults import DEFAULT_LATE_S, SPEC_HELP
from hardware.virtual.rig import VirtualRig
from hardware.virtual.world import KinematicWorld


def open_bus(rig, **options):
    r = rig.rig
    tables = {**{sid: XL320 for sid in r.joint_ids}, r.valve_id: XL330_M077}
    bus = DynamixelBus(BusConfig(port=rig.port, **options), tables)
    bus.open()
    return bus


def late_beyond_retries(bus):
    """Late packets by servo that no retried time-out explains. A slow machine can hold any answer
    past its time-out (the request is retried, its answer comes late): each such adds one of each.
    What is left are the late answers to requests that were not retried: here, the injected ones."""
    bus.clear_input()  # a late answer still on its way is counted too
    return dict(bus.stats.late - bus.stats.retries_by_servo)


def arm(bus, rig):
    """One goal Sync Write (the fault spec's K counts them): every joint told to stay at home."""
    bus.sync_write("goal_position", dict(zip(rig.rig.joint_ids, rig.rig.home_step)))


@pytest.fixture
def rig_with(request):
    made = []

    def _make(faults):
        rig = VirtualRig(KinematicWorld(), faults=faults)
        rig.start()
        made.append(rig)
        return rig

    yield _make
    for rig in made:
        rig.stop()


def test_a_late_ping_answer_is_not_read_as_the_hardware_error_status(rig_with):
    # Issue 45's case: servo 1's PING answer (model 350 = 0x015e) came after its time-out, and the
    # next request to servo 1, a READ of Hardware Error Status, took it for its answer: "0x5e".
    # Here the late answer is held until that READ is on the wire, so it lands inside its transaction.
    rig = rig_with("late=1@1:30")
    bus = open_bus(rig)
    try:
        arm(bus, rig)
        with pytest.raises(CommFault) as lost:
            bus.ping(1, retries=0)
        assert lost.value.kind == "lost"
        assert bus.read(1, "hardware_error_status", alert_ok=True) == 0
        assert bus.ping(1) == XL320.model_number
    finally:
        bus.close()
    assert [(e.servo_id, e.kind) for e in rig.injector.events] == [(1, "late")]
    assert rig.stats.late_packets == 1  # it was sent...
    assert late_beyond_retries(bus) == {1: 1}  # ...and counted as late, not taken


def test_a_lost_answer_to_the_hardware_error_status_read_is_asked_again(rig_with):
    # The 2-hour soak's finding: an overload whose Hardware Error Status read lost its answer was
    # reported as of unknown kind. Servo 1 overloads at write 1; its first status packet after
    # write 1 (the LED write's, with the Alert bit) goes through, its second (the answer to the
    # error-status read) is dropped: the read is sent again and the fault keeps its kind.
    rig = rig_with("overload=1@1,drop=1@1:2")
    bus = open_bus(rig)
    try:
        arm(bus, rig)
        with pytest.raises(HardwareErrorFault) as fault:
            bus.write(1, "led", 1)
        assert fault.value.kind == "overload" and fault.value.error_status == 1, fault.value
    finally:
        bus.close()
    assert [(e.servo_id, e.kind) for e in rig.injector.events] == [(1, "overload"), (1, "drop")]
    assert bus.stats.retries["lost"] >= 1


def test_a_late_answer_inside_the_late_window_is_dropped_not_taken_by_a_read_of_its_shape(rig_with):
    # A READ of Present Position (2 bytes) answered 0.3 s late. The bus listens out its late window
    # (here 0.6 s) after the time-out, drops the late answer that comes in it, and, the servo being
    # alive, asks it again though no retry was allowed. The next request asks servo 1 for its Model
    # Number, also 2 bytes: ID, instruction and length all fit, only the time tells them apart.
    rig = rig_with("late=1@1:0.3")
    bus = open_bus(rig, late_window_ms=600.0, packet_retry_budget_s=5.0)
    try:
        arm(bus, rig)
        assert bus.read(1, "present_position", retries=0) == rig.servo(1).peek("present_position")
        assert bus.read(1, "model_number") == XL320.model_number != rig.servo(1).peek("present_position")
    finally:
        bus.close()
    assert rig.stats.late_packets == 1 and bus.stats.late[1] >= 1
    assert dict(bus.stats.retries_by_servo - bus.stats.late) == {}  # each time-out was a late answer, none lost


def test_a_sync_read_takes_each_answer_once_and_drops_a_late_one(rig_with):
    # Servo 3 moves (every position poll is 0.1 s of its motion) and its answer to the Sync Read
    # comes late: the others are kept, servo 3 is read again on its own once the late window is
    # over, and that READ's answer, where the servo is now, is used; the late one, where it was, is not.
    rig = rig_with("late=3@1:0.3")
    bus = open_bus(rig, late_window_ms=600.0, packet_retry_budget_s=5.0)
    try:
        bus.write(3, "torque_enable", 1)
        goals = dict(zip(rig.rig.joint_ids, rig.rig.home_step))
        goals[3] = rig.rig.joint_min_step[2]  # 620 steps away: two polls and more
        bus.sync_write("goal_position", goals)  # arms the late answer
        ids = tuple(rig.rig.joint_ids)
        values = bus.sync_read("present_position", ids)
        now = {sid: rig.servo(sid).peek("present_position") for sid in ids}
    finally:
        bus.close()
    assert values[3] == now[3] != rig.rig.home_step[2]
    assert all(values[sid] == now[sid] for sid in ids)  # the others stand still
    assert rig.stats.late_packets == 1 and bus.stats.late[3] >= 1
    assert dict(bus.stats.retries_by_servo - bus.stats.late) == {}  # each time-out was a late answer, none lost


def test_the_default_late_fault_lands_inside_the_default_late_window():
    sync_read_wire_ms = 0.01 * 9 * (11 + 6)  # the longest Sync Read's answers at 1 Mbaud
    assert SDK_TIMEOUT_SLACK_MS + sync_read_wire_ms < DEFAULT_LATE_S * 1000 < SDK_TIMEOUT_SLACK_MS + DEFAULT_LATE_WINDOW_MS
    assert f"{DEFAULT_LATE_S:g}" in SPEC_HELP


def test_waiting_for_a_status_packet_leaves_the_cpu(rig_with):
    # dynamixel_sdk polls the port until its time-out; the bus's port sleeps in select() instead.
    # In one process with the virtual rig, that poll held the GIL the rig's thread needed to answer.
    rig = rig_with(None)
    bus = open_bus(rig, late_window_ms=0.0)  # time-outs only
    try:
        wall0, cpu0 = time.monotonic(), time.thread_time()
        for _ in range(5):
            assert bus.try_ping(42, retries=0) is None  # nobody has ID 42: a whole time-out each
        wall_s, cpu_s = time.monotonic() - wall0, time.thread_time() - cpu0
    finally:
        bus.close()
    assert wall_s >= 5 * SDK_TIMEOUT_SLACK_MS / 1000
    assert cpu_s < 0.1 * wall_s, f"{cpu_s * 1000:.1f} ms of CPU in {wall_s * 1000:.0f} ms of waiting"


def test_a_full_garbage_collection_while_a_rig_serves_is_shorter_than_a_packet_time_out():
    # The serving thread needs the GIL to answer, and a full collection holds it while it walks
    # every object: over torch's (this process has it) 0.3 s, past every time-out. The objects the
    # process held before the rig started are frozen out of it while the rig serves.
    heap = [[None] for _ in range(600_000)]  # a heap twice as big as torch's, made before the rig
    gc.collect()
    frozen_before = gc.get_freeze_count()
    with VirtualRig(KinematicWorld()):
        frozen = gc.get_freeze_count()
        t0 = time.perf_counter()
        gc.collect()
        collect_ms = (time.perf_counter() - t0) * 1000
    del heap
    assert collect_ms < SDK_TIMEOUT_SLACK_MS, f"a full collection took {collect_ms:.0f} ms"
    assert frozen >= 600_000 and gc.get_freeze_count() == frozen_before == 0  # the last rig to stop gives them back


class StallingWorld(KinematicWorld):
    """A world whose next position poll stops the whole process for `STALL_S`: it holds the GIL
    (as a full garbage collection does, or as a process the OS does not run for a while), then lets
    the host's thread run 2 ms before the rig answers."""

    STALL_S = 0.15

    def __init__(self):
        super().__init__()
        self.stall_next_poll = False

    def advance(self, duration_s):
        if self.stall_next_poll:
            self.stall_next_poll = False
            end = time.monotonic() + self.STALL_S
            while time.monotonic() < end:  # the GIL held throughout (the test's long switch interval)
                pass
            time.sleep(0.002)
        super().advance(duration_s)


def test_a_stall_of_the_whole_process_is_not_a_lost_packet(rig_with):
    # The SDK's 34 ms ran out while nothing in the process could run, the rig's thread included: the
    # reader wakes past its deadline and must give the rig a moment before it calls the packet lost.
    world = StallingWorld()
    interval = sys.getswitchinterval()
    with VirtualRig(world) as rig:
        bus = open_bus(rig)
        try:
            sys.setswitchinterval(1.0)
            world.stall_next_poll = True
            t0 = time.monotonic()
            position = bus.read(1, "present_position", retries=0)
            took_s = time.monotonic() - t0
        finally:
            sys.setswitchinterval(interval)
            bus.close()
    assert took_s >= StallingWorld.STALL_S > SDK_TIMEOUT_SLACK_MS / 1000  # it did stall past the time-out
    assert position == rig.servo(1).peek("present_position")
    assert dict(bus.stats.late) == {} and dict(bus.stats.faults) == {}
