"""Wall-time accounting by category (env, sampling, losses, optimiser, ...) for the loop and the bench."""

from __future__ import annotations

import time
from collections import defaultdict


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
