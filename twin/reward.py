"""The paper's reward, the one implementation for sim and real (docs/sources.md).

    d_before = |goal - angle before|, d_after = |goal - angle after|  (the short way round)
    progress = d_before - d_after
    R = -1               if |progress| < eps   (no measurable change)
        +10              elif d_after < eps    (goal reached)
        progress/d_before otherwise            (in (-1, 1] towards the goal, < 0 away from it)

eps is the noise tolerance in degrees (the lab used 5).
"""

from __future__ import annotations

from twin.units import angular_distance_deg

DEFAULT_EPS_DEG = 5.0
GOAL_BONUS = 10.0
NO_PROGRESS_PENALTY = -1.0


def reward(before_deg: float, after_deg: float, goal_deg: float, eps_deg: float = DEFAULT_EPS_DEG) -> float:
    """Reward for one step that moved the valve from `before_deg` to `after_deg`."""
    d_before = float(angular_distance_deg(goal_deg, before_deg))
    d_after = float(angular_distance_deg(goal_deg, after_deg))
    progress = d_before - d_after
    if abs(progress) < eps_deg:
        return NO_PROGRESS_PENALTY
    if d_after < eps_deg:
        return GOAL_BONUS
    # |progress| >= eps > 0 and d_before >= |progress|, so d_before > 0 here.
    return progress / d_before


def goal_reached(angle_deg: float, goal_deg: float, eps_deg: float = DEFAULT_EPS_DEG) -> bool:
    """Success: the valve is within eps of the goal (the episode ends as `terminated`)."""
    return float(angular_distance_deg(goal_deg, angle_deg)) < eps_deg
