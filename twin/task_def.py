"""The task definition: what a step earns, what counts as success, how long a step waits.

One named value, shared by sim and rig, written in full into every run's config.json. The paper
prints the reward's cases but not their details; the lab's own code decides them (Cutler et al.,
"Benchmarking Reinforcement Learning Methods for Dexterous Robotic Manipulation with a
Three-Fingered Gripper"; UoA-CARES/gripper_gym at b379990, `reward_function` in
`scripts/environments/RotationEnvironment.py` and `Gripper.move` in `scripts/Gripper.py`, quoted
in docs/sources.md). Definitions, by name:

- "lab" (the default): the lab's function line by line. Both valve angles are rounded to whole
  degrees (Python's round, half to even); a step that starts within 10 deg of the goal earns 10 and
  ends; otherwise delta = d_before - d_after earns -1 when -5 <= delta <= 5 (inclusive), else
  delta / d_before clipped to [-50, 10]; then, if d_after <= 10, +10 is added and the episode ends
  as a success. The valve is read again when a step starts (the lab's `yaw_before`). A move waits
  until every joint is within 10 steps of its goal or 5 s, with no other rule. Task 30-330 draws
  whole-degree rotations (`np.random.randint(30, 330)`: 30..329).
- "strict": this project's definition before the lab's code was read, kept so that every earlier
  result can be reproduced by name: success within < 5 deg, -1 when |progress| < 5 (checked first,
  so a goal step that moved less than 5 deg earns -1), +10 in place of the progress term, unrounded
  angles, 2 s step timeout plus a stall rule (a step ends once no joint moved more than 1 step in
  50 ms).
- "strict-goal-first": "strict" with the goal checked before the no-progress band (+10 on every
  step that reaches the goal), the former `reward_rule = "goal-first"`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from twin.units import angular_distance_deg

NO_PROGRESS_PENALTY = -1.0
# How the goal bonus combines with the step's own term:
#   "added":      the step's term (-1 or the progress ratio) + bonus (the lab's code)
#   "case-order": the paper's cases in print order: no progress (-1) first, then the bonus alone
#   "goal-first": the bonus alone on every step that reaches the goal
BONUS_MODES = ("added", "case-order", "goal-first")


@dataclass(frozen=True)
class StepRule:
    """When a move of the joints ends: every joint within `goal_tolerance_step` (RigConfig) of its
    goal, or `step_timeout_s`, or (stall_window_s > 0) no joint moved more than `stall_motion_step`
    between two reads `stall_window_s` apart."""

    step_timeout_s: float = 5.0
    stall_window_s: float = 0.0
    stall_motion_step: int = 1

    def __post_init__(self) -> None:
        if not self.step_timeout_s > 0:
            raise ValueError(f"step_timeout_s must be > 0 seconds, got {self.step_timeout_s}")
        if self.stall_window_s < 0 or self.stall_motion_step < 0:
            raise ValueError("stall_window_s and stall_motion_step must be >= 0 (0 s: no stall rule)")


@dataclass(frozen=True)
class TaskDefinition:
    """The reward, the success test and the step rule of the valve task, as one recorded value."""

    name: str
    success_tolerance_deg: float
    success_inclusive: bool  # success when d <= tolerance (True) or d < tolerance (False)
    noise_tolerance_deg: float
    no_progress_inclusive: bool  # -1 when |delta| <= tolerance (True) or < tolerance (False)
    round_angles: bool  # valve angles rounded to whole degrees before the distances
    goal_bonus: float
    bonus_mode: str  # BONUS_MODES
    start_within_tolerance_ends: bool  # a step that starts within tolerance earns the bonus and ends
    reread_valve_before_step: bool  # d_before from a fresh reading at the step's start
    reward_min: float | None  # the progress ratio is clipped to [reward_min, reward_max]
    reward_max: float | None
    whole_degree_rotations: bool  # task 30-330 draws whole degrees in [30, 330)
    step_rule: StepRule

    def __post_init__(self) -> None:
        if self.bonus_mode not in BONUS_MODES:
            raise ValueError(f"bonus_mode must be one of {BONUS_MODES}, got {self.bonus_mode!r}")
        if not self.success_tolerance_deg > 0 or not self.noise_tolerance_deg > 0:
            raise ValueError("success_tolerance_deg and noise_tolerance_deg must be > 0 degrees")

    # --- the success test and the reward ------------------------------------------------------
    def _angle(self, angle_deg: float) -> float:
        return float(round(angle_deg)) if self.round_angles else float(angle_deg)

    def _within(self, distance_deg: float) -> bool:
        tol = self.success_tolerance_deg
        return distance_deg <= tol if self.success_inclusive else distance_deg < tol

    def distance_deg(self, angle_deg: float, goal_deg: float) -> float:
        """The short way round from the (rounded, where the definition rounds) angle to the goal."""
        return float(angular_distance_deg(goal_deg, self._angle(angle_deg)))

    def reached(self, angle_deg: float, goal_deg: float) -> bool:
        """Success: the valve is within the success tolerance of the goal."""
        return self._within(self.distance_deg(angle_deg, goal_deg))

    def step_reward(self, before_deg: float, after_deg: float, goal_deg: float) -> tuple[float, bool]:
        """(reward, success) of a step that found the valve at `before_deg` and left it at `after_deg`.
        Success ends the episode as terminated."""
        d_before = self.distance_deg(before_deg, goal_deg)
        d_after = self.distance_deg(after_deg, goal_deg)
        if self.start_within_tolerance_ends and self._within(d_before):
            return self.goal_bonus, True
        reached = self._within(d_after)
        if reached and self.bonus_mode == "goal-first":
            return self.goal_bonus, True
        delta = d_before - d_after
        tol = self.noise_tolerance_deg
        if (abs(delta) <= tol) if self.no_progress_inclusive else (abs(delta) < tol):
            r = NO_PROGRESS_PENALTY
        elif reached and self.bonus_mode == "case-order":
            return self.goal_bonus, True
        else:  # |delta| > 0 and d_before >= |delta|, so d_before > 0 here
            r = delta / d_before
            if self.reward_min is not None:
                r = max(self.reward_min, r)
            if self.reward_max is not None:
                r = min(self.reward_max, r)
        if reached and self.bonus_mode == "added":
            r += self.goal_bonus
        return r, reached

    def value_upper_bound(self, gamma: float, step_reward_extra: float = 0.0) -> float:
        """No discounted return of an episode can exceed this: every step but the last earns at most
        1 (the progress ratio <= 1) plus `step_reward_extra` (what the env adds to every step's reward
        at most: reward_contact, twin.episode), the last that + the bonus. A critic above it overestimates."""
        return (1.0 + step_reward_extra) / (1.0 - gamma) + self.goal_bonus

    # --- records ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


LAB = TaskDefinition(
    name="lab", success_tolerance_deg=10.0, success_inclusive=True, noise_tolerance_deg=5.0,
    no_progress_inclusive=True, round_angles=True, goal_bonus=10.0, bonus_mode="added",
    start_within_tolerance_ends=True, reread_valve_before_step=True, reward_min=-50.0, reward_max=10.0,
    whole_degree_rotations=True, step_rule=StepRule(step_timeout_s=5.0, stall_window_s=0.0),
)
STRICT = TaskDefinition(
    name="strict", success_tolerance_deg=5.0, success_inclusive=False, noise_tolerance_deg=5.0,
    no_progress_inclusive=False, round_angles=False, goal_bonus=10.0, bonus_mode="case-order",
    start_within_tolerance_ends=False, reread_valve_before_step=False, reward_min=None, reward_max=None,
    whole_degree_rotations=False, step_rule=StepRule(step_timeout_s=2.0, stall_window_s=0.05, stall_motion_step=1),
)
STRICT_GOAL_FIRST = dataclasses.replace(STRICT, name="strict-goal-first", bonus_mode="goal-first")

TASK_DEFINITIONS: dict[str, TaskDefinition] = {d.name: d for d in (LAB, STRICT, STRICT_GOAL_FIRST)}
DEFAULT_TASK_DEF = "lab"


def get_task_def(name: str | TaskDefinition) -> TaskDefinition:
    """A definition by name (or itself); an unknown name is a ValueError listing the valid ones."""
    if isinstance(name, TaskDefinition):
        return name
    try:
        return TASK_DEFINITIONS[str(name)]
    except KeyError:
        raise ValueError(
            f"unknown task definition {name!r}; valid: {', '.join(TASK_DEFINITIONS)} "
            "(lab: the paper's lab's code, success within 10 deg; strict: this project's earlier one, "
            "success within < 5 deg)"
        ) from None


def legacy_task_def(reward_rule: str) -> str:
    """The definition a run made before task definitions existed ran under (its config.json has
    `eps_deg = 5` and `reward_rule`, no `task_def`)."""
    names = {"paper": "strict", "goal-first": "strict-goal-first"}
    if reward_rule not in names:
        raise ValueError(f"unknown reward_rule {reward_rule!r} in an older config (valid: paper, goal-first)")
    return names[reward_rule]
