"""What went wrong on the rig and was handled: the fault log's rows and the bus's health counts.

`RigEvents` writes one row per fault and recovery action to faults.csv (hardware.fault_log) and the
same line to the log. `BusHealth` counts faults and recoveries, and per episode closes the bus's
counts (hardware.bus.BusStats: retried packets by kind and by servo, late status packets by servo,
transactions) with one "episode-summary" row: a retried or a late packet is no alarm, so it gets a
count there, not a row of its own. Its `as_dict()` is `summary.json`'s `rig_health`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from hardware.bus import BusStats
from hardware.fault_log import FaultLog

log = logging.getLogger("hardware.backend")  # the rig's one voice in the log, whichever part speaks


class RigEvents:
    """faults.csv rows and log lines; no file until `set_path`."""

    def __init__(self, path: Any = None) -> None:
        self.fault_log: FaultLog | None = None
        if path is not None:
            self.set_path(path)

    def set_path(self, path: Any) -> None:
        self.close()
        self.fault_log = FaultLog(Path(path))

    def __call__(self, servo_id: int | None, kind: str, action: str, attempt: int | str = 0, outcome: str = "",
                 detail: str = "", level: int = logging.INFO) -> None:
        log.log(level, "rig %s: servo=%s kind=%s attempt=%s %s %s", action, servo_id, kind, attempt, outcome, detail)
        if self.fault_log is not None:
            self.fault_log.append(servo_id, kind, action, attempt, outcome, detail)

    def close(self) -> None:
        if self.fault_log is not None:
            self.fault_log.close()


class BusHealth:
    """Faults, recoveries and episodes, and the bus's counts per episode."""

    def __init__(self, stats: BusStats, events: RigEvents) -> None:
        self.stats, self.events = stats, events
        self.faults = 0
        self.recoveries = 0
        self.episodes = 0  # begun so far
        self._mark: tuple[dict, int, int] | None = None  # bus counts, faults, recoveries at its start

    def begin_episode(self) -> None:
        """Close the previous episode's counts with its summary row, and start counting anew."""
        self.end_episode()
        self.episodes += 1
        self._mark = (self.stats.snapshot(), self.faults, self.recoveries)

    def end_episode(self) -> None:
        """faults.csv: one "episode-summary" row with the episode's retried packets (by kind and by
        servo), transactions, faults and recoveries. Nothing if no episode is open."""
        if self._mark is None:
            return
        before, faults0, recoveries0 = self._mark
        self._mark = None
        now = self.stats.snapshot()

        def delta(name: str) -> dict:
            return {k: v - before[name].get(k, 0) for k, v in now[name].items() if v - before[name].get(k, 0)}

        retries, by_servo, late = delta("retries"), delta("retries_by_servo"), delta("late")
        faults, recoveries = self.faults - faults0, self.recoveries - recoveries0
        detail = (f"packets retried: {sum(retries.values())} ({_counts(retries)}); by servo: {_counts(by_servo)}; "
                  f"late packets dropped: {sum(late.values())} (by servo: {_counts(late)}); "
                  f"transactions: {sum(delta('transactions').values())}; faults: {faults}; recoveries: {recoveries}")
        quiet = not (retries or late or faults)  # a clean episode is a row in faults.csv, not a line on the console
        self.events(None, "packets", "episode-summary", self.episodes, "faulted" if faults else "ok", detail,
                    level=logging.DEBUG if quiet else logging.INFO)

    def as_dict(self) -> dict[str, Any]:
        s = self.stats
        return {
            "packets_retried": dict(s.retries),
            "packets_retried_by_servo": {str(k): v for k, v in sorted(s.retries_by_servo.items())},
            "packets_late_by_servo": {str(k): v for k, v in sorted(s.late.items())},
            "packet_errors": dict(s.faults),
            "transactions": sum(s.transactions.values()),
            "faults": self.faults,
            "recoveries": self.recoveries,
            "episodes": self.episodes,
        }


def _counts(counter: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(counter.items(), key=lambda kv: str(kv[0]))) or "none"
