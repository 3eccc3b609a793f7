"""Wall-time accounting by category (env, sampling, losses, optimiser, ...) for the loop and the bench."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class Timer:
    """Accumulates seconds per category; `now()` is time.perf_counter (cheap enough per update)."""

    now = staticmethod(time.perf_counter)

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def add(self, category: str, seconds: float) -> None:
        self.seconds[category] += seconds

    def reset(self) -> None:
        self.seconds.clear()

    def as_dict(self) -> dict[str, float]:
        return dict(self.seconds)


class Timers:
    """Several Timers as one: each section's seconds go to every one of them (the lanes of a
    lockstep tick share its work, so each lane's breakdown is the whole tick's)."""

    def __init__(self, timers: list[Timer]) -> None:
        self.timers = list(timers)

    def add(self, category: str, seconds: float) -> None:
        for t in self.timers:
            t.add(category, seconds)

    @contextmanager
    def section(self, category: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(category, time.perf_counter() - t0)
