"""The virtual rig's --faults syntax and its seeded draws."""

import pytest

from hardware.virtual.faults import DEFAULT_LATE_S, FaultInjector, FaultSpec, PacketFault, Scheduled


def test_parse_every_item():
    spec = FaultSpec.parse("seed=3, drop=0.01, crc=2@5, overload=5@40, overheat=0.1, vanish=2@80:1.5, "
                           "vanish=0.2:0.5, encoder-delay=0.05, first-reboot-silent=0")
    assert spec.seed == 3 and spec.rates == {"drop": 0.01, "overheat": 0.1, "vanish": 0.2}
    assert spec.vanish_rate_duration_s == 0.5 and spec.encoder_delay_s == 0.05 and not spec.first_reboot_silent
    assert Scheduled("crc", 2, 5) in spec.scheduled
    assert Scheduled("overload", 5, 40) in spec.scheduled
    assert Scheduled("vanish", 2, 80, 1.5) in spec.scheduled
    assert FaultSpec.parse("") == FaultSpec() and FaultSpec().first_reboot_silent
    late = FaultSpec.parse("late=0.02:0.1, late=4@7, late=5@9:2")
    assert late.rates == {"late": 0.02} and late.late_rate_delay_s == 0.1
    assert late.scheduled == (Scheduled("late", 4, 7, DEFAULT_LATE_S), Scheduled("late", 5, 9, 2.0))
    assert FaultSpec.parse("late=0.5").late_rate_delay_s == DEFAULT_LATE_S
    nth = FaultSpec.parse("drop=4@7:2, crc=5@9")
    assert nth.scheduled == (Scheduled("drop", 4, 7, 0.0, 2), Scheduled("crc", 5, 9, 0.0, 1))


@pytest.mark.parametrize("bad, wrong, form", [
    ("drop", "no value", "drop=P"), ("drop=2", "probability 2 is outside 0-1", "drop=ID@K"),
    ("vanish=1@3", "needs how long", "vanish=ID@K:S"), ("overload=5@0", "goal write K 0 is below 1", "overload=ID@K"),
    ("overload=300@4", "servo ID 300 is outside 0-252", "overload=ID@K"),
    ("seed=x", "seed 'x' is not a whole number", "seed=N"), ("seed=-1", "seed -1 is below 0", "seed=N"),
    ("first-reboot-silent=yes", "'yes' is neither 0 nor 1", "first-reboot-silent=0 or first-reboot-silent=1"),
    ("first-reboot-silent=2", "'2' is neither 0 nor 1", "first-reboot-silent=0 or first-reboot-silent=1"),
    ("encoder-delay=-1", "delay -1 is below 0", "encoder-delay=S"), ("encoder-delay=nan", "not a finite", "encoder-delay=S"),
    ("late=2", "probability 2 is outside 0-1", "late=ID@K[:S]"), ("late=1@3:-1", "-1 is below 0", "late=P[:S]"),
    ("late=0.1:soon", "'soon' is not a number", "late=P[:S]"), ("vanish=0.1:inf", "not a finite", "vanish=P:S"),
    ("drop=3@1:0", "packet count N after ':' 0 is below 1", "drop=ID@K[:N]"),
    ("crc=3@1:1.5", "not a whole number", "crc=ID@K[:N]"), ("drop=0.1:2", "not a number", "drop=ID@K[:N]"),
])
def test_a_bad_item_says_what_is_wrong_and_its_valid_form(bad, wrong, form):
    """issue 45, item 16: 'seed=x', 'encoder-delay=-1' and 'first-reboot-silent=2' got one generic
    message about rates and vanish that named neither the fault nor the item's own form."""
    with pytest.raises(ValueError) as info:
        FaultSpec.parse(f"seed=1,{bad}")
    message = str(info.value)
    assert f"item {bad!r}" in message and wrong in message and form in message, message
    assert "\n" not in message


def test_an_unknown_kind_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown fault kind 'bogus'.*valid: seed, drop, crc, late"):
        FaultSpec.parse("bogus=1")


def test_scheduled_faults_fire_at_their_write():
    inj = FaultInjector("overload=4@2,drop=3@1", joint_ids=tuple(range(1, 10)))
    assert inj.on_goal_write() == []  # write 1 arms the drop for servo 3
    assert inj.packet_fault(2) is None and inj.packet_fault(3) == PacketFault("drop") and inj.packet_fault(3) is None
    assert [s.servo_id for s in inj.on_goal_write()] == [4]
    assert [(e.servo_id, e.kind, e.goal_write) for e in inj.events] == [(3, "drop", 1), (4, "overload", 2)]


def test_a_scheduled_drop_hits_the_nth_packet_after_its_write():
    # drop=3@1:2 lets servo 3's first status packet after write 1 through and drops the second;
    # a drop=3@1 beside it takes the first: each counts every packet of its servo.
    inj = FaultInjector("drop=3@1:2", joint_ids=tuple(range(1, 10)))
    inj.on_goal_write()
    assert [inj.packet_fault(3), inj.packet_fault(2), inj.packet_fault(3), inj.packet_fault(3)] == [
        None, None, PacketFault("drop"), None]
    both = FaultInjector("drop=3@1:2,crc=3@1", joint_ids=tuple(range(1, 10)))
    both.on_goal_write()
    assert [both.packet_fault(3), both.packet_fault(3), both.packet_fault(3)] == [
        PacketFault("crc"), PacketFault("drop"), None]


def test_a_late_packet_fault_carries_its_delay_once_per_item():
    inj = FaultInjector("late=3@1:0.2,late=3@1", joint_ids=tuple(range(1, 10)))
    inj.on_goal_write()
    assert [inj.packet_fault(3), inj.packet_fault(3), inj.packet_fault(3)] == [
        PacketFault("late", 0.2), PacketFault("late", DEFAULT_LATE_S), None]
    assert [(e.servo_id, e.kind) for e in inj.events] == [(3, "late"), (3, "late")]


def test_random_faults_reproduce_with_the_seed_and_differ_without():
    def run(seed):
        inj = FaultInjector(f"seed={seed},drop=0.05,crc=0.05,overload=0.05", joint_ids=tuple(range(1, 10)))
        for _ in range(200):
            inj.on_goal_write()
            for sid in range(1, 11):
                inj.packet_fault(sid)
        return [(e.goal_write, e.servo_id, e.kind) for e in inj.events]

    a, b, c = run(7), run(7), run(8)
    assert a == b and a != c
    kinds = {k for _, _, k in a}
    assert kinds == {"drop", "crc", "overload"}
    n_packets = 200 * 10
    drops = sum(k == "drop" for _, _, k in a)
    assert 0.02 * n_packets < drops < 0.08 * n_packets
