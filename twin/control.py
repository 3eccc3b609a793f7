"""How an action moves the joints: position control (the paper's) or velocity control (its future
work), the same on the twin and the rig.

- "position": the action in [-1, 1]^9 maps linearly onto each joint's limits; the joints move
  there under the task definition's step rule (twin.backend.ServoBackend.move_to_steps).
- "velocity": the action is each joint's signed speed. |a| x the rig's speed limit is written to
  the XL-320's Moving Speed register (32, 0.111 rpm per unit) and the goal is the joint limit the
  sign points to, for `VELOCITY_PERIOD_S`; then every joint holds where it is (goal = present
  position, Moving Speed back to the rig's limit). A joint whose |a| rounds to 0 units holds from
  the start (in joint mode 0 would mean "no speed limit").

Why joint mode and not wheel mode (Control Mode, register 11 = 1, where register 32 is an output
ratio with the direction in bit 10), although the lab's code at the paper's commit used wheel mode
(gripper_gym b379990, `Gripper.move_velocity`; docs/sources.md, "Velocity control"):
- in joint mode the servo's own firmware stops every joint at its limit (the goal IS the limit,
  clamped on both backends by RigConfig.clamp_steps), even when the host stalls or packets are
  lost; in wheel mode nothing but the host's polling stands between a finger and the frame;
- leaving every step in joint mode holding a pose, from wheel mode, takes two Control Mode writes
  per servo per step, in EEPROM, with torque off in between (the fingers go limp in contact);
- the speed register means the same thing as in position control, so the twin's firmware
  emulation (twin.sim.physics) covers it unchanged, and so does the virtual rig.
The lab's own library later added exactly this variant (cares_lib 0b933c9, 2023-10-06,
`Servo.move_velocity_joint`: the goal at the min or max limit by sign, the speed |v|).
"""

from __future__ import annotations

import numbers
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from twin.rig import N_JOINTS, RigConfig

ControlMode = Literal["position", "velocity"]  # the env setting `control` (twin.env_config) is typed by it
CONTROL_MODES: tuple[str, ...] = get_args(ControlMode)
# Seconds a velocity command runs before the joints hold: the lab's SLEEP_TIME after
# `move_velocity` (gripper_gym b379990, scripts/environments/Environment.py).
VELOCITY_PERIOD_S = 0.5
# The longest a velocity action may run: twice the longest position step of any task definition
# (the lab's 5 s time-out, twin.task_def), so a 50-step episode lasts at most 500 s on the rig.
# At the rig's speed limit a joint crosses its whole range in about 2.3 s; a longer period only
# holds the joints at their limits, and 1e9 s would run for months with no output.
VELOCITY_PERIOD_MAX_S = 10.0


def check_velocity_period_s(value: object) -> float:
    """`value` as a velocity period in seconds, in (0, VELOCITY_PERIOD_MAX_S]; a ValueError that
    names the setting otherwise. A number only: "0.5" from a file or `gym.make` is refused in words
    (as every typed setting of a config is), not a TypeError from a comparison deep in the env."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"velocity_period_s is a number of seconds, got {value!r} ({type(value).__name__}): "
                         f"give e.g. 0.5, not a string")
    seconds = float(value)
    if not 0 < seconds <= VELOCITY_PERIOD_MAX_S:  # NaN fails too
        raise ValueError(f"velocity_period_s must be > 0 and <= {VELOCITY_PERIOD_MAX_S:g} seconds (a velocity "
                         f"action runs that long per step), got {value!r}")
    return seconds


def clip_action(action: ArrayLike) -> NDArray[np.float64]:
    """The action as 9 numbers in [-1, 1]: a wrong shape or NaN is the caller's bug, said plainly."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (N_JOINTS,):  # no silent flattening: a (3, 3) or (1, 9) action is a caller's bug
        raise ValueError(f"an action has shape ({N_JOINTS},), one value per joint; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a.tolist()}; check the policy's output")
    return np.clip(a, -1.0, 1.0)


def velocity_command(action: ArrayLike, present_step: NDArray[np.int64], rig: RigConfig
                     ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(goal steps, Moving Speed units) of a velocity action: the limit the sign points to at
    |a| x the rig's speed limit; a joint whose speed rounds to 0 holds its present position."""
    if rig.speed_limit_raw <= 0:
        raise ValueError("velocity control needs a speed limit (RigConfig.speed_limit_raw > 0): in joint "
                         "mode 0 means no limit, so no speed could be commanded")
    a = clip_action(action)
    speed = np.rint(np.abs(a) * rig.speed_limit_raw).astype(np.int64)
    limit = np.where(a > 0, rig.joint_max_step, rig.joint_min_step)
    goal = rig.clamp_steps(np.where(speed > 0, limit, present_step))
    return goal, np.where(speed > 0, speed, rig.speed_limit_raw).astype(np.int64)
