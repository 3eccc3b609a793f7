"""The run's best policy, kept as the paper's own code kept its `best_` model.

UoA-CARES/gripper_gym (`scripts/GripperTrainer.py`, `train`, September 2023; docs/sources.md,
"The paper's code") checks after every good training step, once that step's gradient updates have
run, whether the episode's return so far beats the best return of every earlier check, and if so
saves the networks as `best_`; its final test (`evaluate_at_end`) loads that model, not the last one.
`BestPolicy` is that record for one run: the actor's weights at the newest record, with the
return, the step count and the episode that set it. It is part of the run's checkpoint, so a
resumed run keeps it (and in sim re-sets the same records on the episodes it re-runs), and
`gripper-twin evaluate RUN --policy best` tests it. Keeping it changes nothing that is computed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class BestPolicy:
    """The best running return of any training episode so far, and the actor right after it."""

    return_: float = -math.inf
    steps: int | None = None  # the run's step count after the step that set the record
    episode: int | None = None  # the training episode (1-based) that set it
    policy: torch.Tensor | None = None  # the actor's weights, `Agent.policy_fingerprint()` layout

    def offer(self, running_return: float, steps: int, episode: int, policy: Callable[[], torch.Tensor]) -> bool:
        """A record when `running_return` beats the best so far: keep `policy()` (called only then;
        it returns a copy, as `Agent.policy_fingerprint()` does)."""
        if not running_return > self.return_:
            return False
        self.return_, self.steps, self.episode = float(running_return), int(steps), int(episode)
        self.policy = policy()
        return True

    def state_dict(self) -> dict[str, Any]:
        return {"return": self.return_, "steps": self.steps, "episode": self.episode, "policy": self.policy}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.return_ = float(state["return"])
        self.steps = None if state["steps"] is None else int(state["steps"])
        self.episode = None if state["episode"] is None else int(state["episode"])
        self.policy = state["policy"]

    def summary(self) -> dict[str, Any] | None:
        """Where the record was set (for summary.json), or None before any."""
        if self.policy is None:
            return None
        return {"return": round(self.return_, 6), "steps": self.steps, "episode": self.episode}


__all__ = ["BestPolicy"]
