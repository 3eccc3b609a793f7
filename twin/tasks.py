"""The paper's three tasks: how a goal is drawn from the start angle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Task:
    name: str
    gym_id: str
    description: str

    def sample_rotation_deg(self, rng: np.random.Generator, whole_degrees: bool = False) -> float:
        """The rotation asked for. `whole_degrees`: 30-330 draws an integer in [30, 330), as the lab's
        code did (`np.random.randint(30, 330)`, twin.task_def); otherwise a real number."""
        if self.name == "90":
            return 90.0
        if self.name == "90-180-270":
            return float(rng.choice((90.0, 180.0, 270.0)))
        if self.name == "30-330":
            return float(rng.integers(30, 330)) if whole_degrees else float(rng.uniform(30.0, 330.0))
        raise AssertionError(self.name)  # unreachable: TASKS is the only source of Task objects

    def sample_goal_deg(self, start_deg: float, rng: np.random.Generator, whole_degrees: bool = False) -> float:
        return float(np.mod(start_deg + self.sample_rotation_deg(rng, whole_degrees), 360.0))


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("90", "GripperTwin/Valve90-v0", "rotate the valve by 90 deg"),
        Task("90-180-270", "GripperTwin/Valve90_180_270-v0", "rotate by one of 90, 180, 270 deg"),
        Task("30-330", "GripperTwin/Valve30_330-v0", "rotate by any angle in [30, 330] deg"),
    )
}


def get_task(name: str) -> Task:
    try:
        return TASKS[str(name)]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}") from None
