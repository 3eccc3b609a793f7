"""The machine a process runs on, as the twin's and the training's parallel work sizes itself."""

from __future__ import annotations

import os


def available_cores() -> int:
    """The cores this process may use (its CPU affinity where the OS has one, as under `taskset`
    or a container's CPU set), not the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


__all__ = ["available_cores"]
