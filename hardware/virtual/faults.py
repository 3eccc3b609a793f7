"""Fault injection for the virtual rig: the `--faults SPEC` syntax, parsed and seeded.

    SPEC  := ITEM[,ITEM...]
    ITEM  := seed=N                    seed of every random draw below (default 0)
           | drop=P | drop=ID@K[:N]    lose status packets: each with probability P, or the next
                                       one servo ID sends after the K-th goal Sync Write (with
                                       :N, the N-th one it sends after it; default 1)
           | crc=P  | crc=ID@K[:N]     corrupt the CRC of status packets (same forms)
           | late=P[:S] | late=ID@K[:S]   send status packets S seconds late (default 0.051: past
                                       the SDK's 34 ms time-out, inside the bus's late window
                                       after it), or as the host's next instruction packet
                                       comes if that is sooner (then inside its transaction)
           | overload=P | overload=ID@K   hardware-error bit: servo ID (or, at each goal Sync Write
           | overheat=... | voltage=...    with probability P, a random joint) sets that error bit
                                       from the K-th goal Sync Write on; its torque drops to 0 and
                                       goals are ignored until it gets a REBOOT
           | vanish=P:S | vanish=ID@K:S   the servo stops answering for S wall-clock seconds
           | encoder-delay=S           the XL330 reports where the valve was S simulated seconds ago
           | first-reboot-silent=0|1   the first REBOOT each servo gets sends no status packet
                                       although the servo reboots (default 1, as the rig does)

K counts the goal-position Sync Writes the rig has received since it started, from 1 (one per
control step). Example: "seed=3,drop=0.001,late=0.001,overload=5@40,vanish=2@80:1.5,encoder-delay=0.05".
Every injected fault is recorded in `FaultInjector.events` so tests can compare it with what the
backend logged.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from hardware.config import DEFAULT_LATE_WINDOW_MS, SDK_TIMEOUT_SLACK_MS

ERROR_KINDS = ("overload", "overheat", "voltage")
PACKET_KINDS = ("drop", "crc", "late")
# How late a `late` status packet goes out by default: past the SDK's packet time-out by half the
# bus's late window (BusConfig.late_window_ms), so that the bus has timed out and is listening for it.
DEFAULT_LATE_S = (SDK_TIMEOUT_SLACK_MS + DEFAULT_LATE_WINDOW_MS / 2) / 1000.0
SPEC_HELP = __doc__.split("\n\n")[1] if __doc__ else ""


@dataclass(frozen=True)
class Scheduled:
    kind: str  # drop, crc, late, overload, overheat, voltage, vanish
    servo_id: int
    at_write: int  # the K-th goal Sync Write (1-based)
    duration_s: float = 0.0  # vanish: how long the servo is gone; late: how late its packet goes out
    nth_packet: int = 1  # drop, crc: which status packet after the K-th write is hit (1: the next)


@dataclass(frozen=True)
class PacketFault:
    """What happens to one status packet: "drop", "crc" or "late" (by `delay_s`)."""

    kind: str
    delay_s: float = 0.0


@dataclass(frozen=True)
class FaultSpec:
    seed: int = 0
    rates: dict[str, float] = field(default_factory=dict)  # kind -> probability
    vanish_rate_duration_s: float = 0.0
    late_rate_delay_s: float = DEFAULT_LATE_S
    scheduled: tuple[Scheduled, ...] = ()
    encoder_delay_s: float = 0.0
    first_reboot_silent: bool = True

    @classmethod
    def parse(cls, spec: str | None) -> "FaultSpec":
        """Parse the `--faults` syntax (see the module docstring); a ValueError names the bad item,
        what is wrong with it and the item's valid form (one line: the CLI prints it, exit 2)."""
        if spec is None or not spec.strip():
            return cls()
        seed = 0
        rates: dict[str, float] = {}
        vanish_s = 0.0
        late_s = DEFAULT_LATE_S
        scheduled: list[Scheduled] = []
        delay_s = 0.0
        silent = True
        for item in (s.strip() for s in spec.split(",")):
            if not item:
                continue
            key, sep, value = item.partition("=")
            key = key.strip().lower().replace("_", "-")
            value = value.strip()
            if key not in ITEM_FORMS:
                raise ValueError(f"unknown fault kind {key!r} in {item!r}; valid: {', '.join(ITEM_FORMS)}; "
                                 "see `gripper-twin virtual-rig --help`")
            try:
                if not sep or not value:
                    raise _BadItem("it has no value")
                if key == "seed":
                    seed = int(_number(value, "the seed", whole=True))
                elif key == "encoder-delay":
                    delay_s = _number(value, "the delay")
                elif key == "first-reboot-silent":
                    if value not in ("0", "1"):
                        raise _BadItem(f"{value!r} is neither 0 nor 1")
                    silent = value == "1"
                else:
                    duration = DEFAULT_LATE_S if key == "late" else 0.0
                    nth = 1
                    if key in ("drop", "crc") and "@" in value:
                        value, colon, n = value.partition(":")
                        if colon:
                            nth = int(_number(n, "the packet count N after ':'", whole=True, lo=1))
                    if key in ("vanish", "late"):
                        value, colon, dur = value.partition(":")
                        if colon:
                            duration = _number(dur, "the seconds after ':'")
                        elif key == "vanish":
                            raise _BadItem("a vanish needs how long the servo is gone, ':SECONDS'")
                    if "@" in value:
                        sid, _, k = value.partition("@")
                        servo_id = int(_number(sid, "the servo ID", whole=True, hi=252))
                        at_write = int(_number(k, "the goal write K", whole=True, lo=1))
                        scheduled.append(Scheduled(key, servo_id, at_write, duration, nth))
                    else:
                        rates[key] = _number(value, "the probability", hi=1.0)
                        if key == "vanish":
                            vanish_s = duration
                        elif key == "late":
                            late_s = duration
            except _BadItem as bad:
                raise ValueError(f"bad fault spec item {item!r}: {bad}; the form is {ITEM_FORMS[key]}") from None
        return cls(seed, rates, vanish_s, late_s, tuple(scheduled), delay_s, silent)


_RATE_OR_ONCE = "{k}=P (a probability in [0, 1]) or {k}=ID@K (servo ID 0-252, from goal write K >= 1), e.g. {k}={e}"
_PACKET_ONCE = ("{k}=P (a probability in [0, 1]) or {k}=ID@K[:N] (servo ID 0-252, goal write K >= 1, the N-th status "
                "packet after it, N >= 1, default 1), e.g. {k}={e}")
# Each item's valid form, for the message on a bad one (the module docstring has the syntax).
ITEM_FORMS: dict[str, str] = {
    "seed": "seed=N, a whole number >= 0, e.g. seed=3",
    **{k: _PACKET_ONCE.format(k=k, e=e) for k, e in (("drop", "0.01"), ("crc", "2@5:2"))},
    "late": "late=P[:S] or late=ID@K[:S] (P in [0, 1], servo ID 0-252, K >= 1, S seconds late >= 0), e.g. late=3@10:0.2",
    **{k: _RATE_OR_ONCE.format(k=k, e="5@40") for k in ERROR_KINDS},
    "vanish": "vanish=P:S or vanish=ID@K:S (P in [0, 1], servo ID 0-252, K >= 1, S seconds gone >= 0), "
              "e.g. vanish=2@80:1.5",
    "encoder-delay": "encoder-delay=S, simulated seconds >= 0, e.g. encoder-delay=0.05",
    "first-reboot-silent": "first-reboot-silent=0 or first-reboot-silent=1",
}


class _BadItem(ValueError):
    """What is wrong with one item's value (FaultSpec.parse adds the item and its form)."""


def _number(text: str, what: str, *, whole: bool = False, lo: float = 0.0, hi: float | None = None) -> float:
    """`text` as a finite number in [lo, hi] (a whole one if `whole`), else _BadItem saying which bound."""
    try:
        x = float(int(text)) if whole else float(text)
    except ValueError:
        raise _BadItem(f"{what} {text!r} is not a {'whole number' if whole else 'number'}") from None
    if not math.isfinite(x):
        raise _BadItem(f"{what} {text!r} is not a finite number")
    if x < lo or (hi is not None and x > hi):
        raise _BadItem(f"{what} {text} is outside {lo:g}-{hi:g}" if hi is not None else f"{what} {text} is below {lo:g}")
    return x


@dataclass(frozen=True)
class InjectedFault:
    wall_s: float
    goal_write: int  # how many goal Sync Writes the rig had seen
    servo_id: int
    kind: str


class FaultInjector:
    """Draws the faults of a `FaultSpec` with its own seeded generator (reproducible sequences)."""

    def __init__(self, spec: FaultSpec | str | None, joint_ids: tuple[int, ...]) -> None:
        self.spec = spec if isinstance(spec, FaultSpec) else FaultSpec.parse(spec)
        self.rng = np.random.default_rng(self.spec.seed)
        self.joint_ids = tuple(joint_ids)
        self.goal_writes = 0
        self.events: list[InjectedFault] = []
        # (kind, id) -> per packet to hit: [status packets still to let through first, its delay]
        self._pending_packet: dict[tuple[str, int], list[list]] = {}

    def _record(self, servo_id: int, kind: str) -> None:
        self.events.append(InjectedFault(time.monotonic(), self.goal_writes, servo_id, kind))

    def on_goal_write(self) -> list[Scheduled]:
        """Count a goal Sync Write; return the servo faults (error bits, vanish) that start now."""
        self.goal_writes += 1
        starting: list[Scheduled] = []
        for s in self.spec.scheduled:
            if s.at_write == self.goal_writes:
                if s.kind in PACKET_KINDS:
                    self._pending_packet.setdefault((s.kind, s.servo_id), []).append([s.nth_packet - 1, s.duration_s])
                else:
                    starting.append(s)
        for kind in ERROR_KINDS + ("vanish",):
            p = self.spec.rates.get(kind, 0.0)
            if p > 0 and self.rng.random() < p:
                sid = int(self.joint_ids[int(self.rng.integers(len(self.joint_ids)))])
                starting.append(Scheduled(kind, sid, self.goal_writes, self.spec.vanish_rate_duration_s))
        for s in starting:
            self._record(s.servo_id, s.kind)
        return starting

    def packet_fault(self, servo_id: int) -> PacketFault | None:
        """For a status packet about to go out from `servo_id`: None, or what happens to it."""
        hit: PacketFault | None = None
        for kind in PACKET_KINDS:  # every scheduled fault counts this packet; the first one due takes it
            pending = self._pending_packet.get((kind, servo_id), [])
            for entry in list(pending):
                if entry[0] == 0 and hit is None:
                    pending.remove(entry)
                    hit = PacketFault(kind, entry[1])
                elif entry[0] > 0:
                    entry[0] -= 1
        if hit is not None:
            self._record(servo_id, hit.kind)
            return hit
        for kind in PACKET_KINDS:
            p = self.spec.rates.get(kind, 0.0)
            if p > 0 and self.rng.random() < p:
                self._record(servo_id, kind)
                return PacketFault(kind, self.spec.late_rate_delay_s if kind == "late" else 0.0)
        return None
