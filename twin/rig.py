"""The rig's configuration shared by sim and real: IDs, joint limits, home pose, step semantics.

Defaults are the lab's rig (docs/sources.md, "The rig"). Limits differ per build, so every
value is per joint and can be overridden from a config file (`RigConfig.from_dict`).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from twin.units import xl320_deg_to_step, xl320_step_to_deg

log = logging.getLogger(__name__)

# Settings a rig file or recording made before task definitions may hold (twin.task_def.StepRule).
MOVED_TO_TASK_DEF = ("step_timeout_s", "stall_window_s", "stall_motion_step")

N_FINGERS = 3
JOINTS_PER_FINGER = 3
N_JOINTS = N_FINGERS * JOINTS_PER_FINGER
JOINT_NAMES = tuple(
    f"finger{f + 1}_{part}" for f in range(N_FINGERS) for part in ("base", "middle", "tip")
)


@dataclass(frozen=True)
class RigConfig:
    """Everything above the backend needs to know about the rig. Raw values are XL-320 steps."""

    joint_ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9)
    valve_id: int = 10
    joint_min_step: tuple[int, ...] = (100, 250, 130, 100, 198, 152, 100, 250, 140)
    joint_max_step: tuple[int, ...] = (900, 450, 820, 900, 450, 820, 900, 450, 820)
    home_step: tuple[int, ...] = (512, 250, 750, 512, 250, 750, 512, 250, 750)
    torque_limit_raw: int = 200  # XL-320 register 35 (of 1023)
    speed_limit_raw: int = 200  # XL-320 register 32, 0.111 rpm/unit
    goal_tolerance_step: int = 10  # a step ends when every joint is this close to its goal (or on
    # the task definition's step rule: twin.task_def.StepRule, its timeout and any stall rule)
    poll_interval_s: float = 0.01  # how often a step re-reads positions while waiting
    valve_reset_tolerance_deg: float = 3.0  # a valve reset is checked against its target
    valve_reset_timeout_s: float = 3.0  # how long the XL330 may take to reach a start angle
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        n = len(self.joint_ids)
        for name in ("joint_min_step", "joint_max_step", "home_step"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"RigConfig.{name} has {len(getattr(self, name))} values but there are {n} "
                    f"joints (joint_ids={self.joint_ids}); give one value per joint."
                )
        if n != N_JOINTS:
            raise ValueError(f"the gripper has {N_JOINTS} joints, RigConfig.joint_ids lists {n}")
        lo, hi = np.asarray(self.joint_min_step), np.asarray(self.joint_max_step)
        if np.any(lo >= hi) or np.any(lo < 0) or np.any(hi > 1023):
            raise ValueError(
                "RigConfig joint limits must satisfy 0 <= min < max <= 1023 (XL-320 steps); got "
                f"min={self.joint_min_step}, max={self.joint_max_step}"
            )
        home = np.asarray(self.home_step)
        if np.any(home < lo) or np.any(home > hi):
            raise ValueError(
                f"RigConfig.home_step {self.home_step} lies outside the joint limits "
                f"[{self.joint_min_step}, {self.joint_max_step}]"
            )
        if len(set(self.joint_ids) | {self.valve_id}) != n + 1:
            raise ValueError(f"servo IDs must be distinct: joints {self.joint_ids}, valve {self.valve_id}")

    # Derived views (computed, never stored twice).
    @property
    def joint_min_deg(self) -> NDArray[np.float64]:
        return xl320_step_to_deg(self.joint_min_step)

    @property
    def joint_max_deg(self) -> NDArray[np.float64]:
        return xl320_step_to_deg(self.joint_max_step)

    @property
    def home_deg(self) -> NDArray[np.float64]:
        return xl320_step_to_deg(self.home_step)

    def clamp_steps(self, steps: ArrayLike) -> NDArray[np.int64]:
        """Clamp raw goal steps into the joint limits (the guarantee both backends rely on).

        Float input is clamped before it becomes an integer, so a huge goal lands on the right end
        (a cast first would wrap 1e30 round to the other end); NaN or inf is a ValueError.
        """
        a = np.asarray(steps)
        if a.dtype.kind == "f":
            if not np.all(np.isfinite(a)):
                raise ValueError(f"goal steps must be finite numbers, got {a.tolist()}")
            a = np.rint(np.clip(a, self.joint_min_step, self.joint_max_step))
        return np.clip(a.astype(np.int64), self.joint_min_step, self.joint_max_step)

    def targets_deg_to_steps(self, targets_deg: ArrayLike) -> NDArray[np.int64]:
        """Target angles (deg) to raw goal steps, clamped to the limits. NaN is an error."""
        t = np.asarray(targets_deg, dtype=np.float64)
        if t.shape != (N_JOINTS,):
            raise ValueError(f"expected {N_JOINTS} joint targets, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"joint targets must be finite numbers, got {t.tolist()}")
        return self.clamp_steps(xl320_deg_to_step(t))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("extra")
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RigConfig":
        d = dict(d)
        moved = sorted(k for k in MOVED_TO_TASK_DEF if d.pop(k, None) is not None)
        if moved:  # older recordings and rig files carry them; the task definition decides them now
            log.warning("rig setting(s) %s ignored: a step's timeout and stall rule are part of the task "
                        "definition now (--task-def; twin/task_def.py)", ", ".join(moved))
        known = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown rig setting(s) {sorted(unknown)}; valid ones: {sorted(known)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)
