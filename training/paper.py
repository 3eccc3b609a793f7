"""The paper's numbers that results are compared against: one table, in one place.

Success rate of the final policies on the real rig (docs/sources.md, "The paper's benchmark";
the paper's Table "Success rate of the final trained RL models").
"""

from __future__ import annotations

TASK_ORDER = ("90", "90-180-270", "30-330")
ALGO_ORDER = ("td3", "ddpg", "sac")
ALGO_LABELS = {"td3": "TD3", "ddpg": "DDPG", "sac": "SAC"}
TASK_LABELS = {"90": "90", "90-180-270": "90-180-270", "30-330": "30-330"}

PAPER_REAL_SUCCESS: dict[tuple[str, str], float] = {
    ("td3", "90"): 1.00, ("td3", "90-180-270"): 0.99, ("td3", "30-330"): 0.93,
    ("ddpg", "90"): 0.87, ("ddpg", "90-180-270"): 0.93, ("ddpg", "30-330"): 0.91,
    ("sac", "90"): 0.88, ("sac", "90-180-270"): 0.65, ("sac", "30-330"): 0.55,
}


def paper_success(algo: str, task: str) -> float | None:
    return PAPER_REAL_SUCCESS.get((algo, task))
