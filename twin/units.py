"""Servo units: the one place where raw steps and degrees are converted.

Sources (docs/sources.md, ROBOTIS e-Manual):
- XL-320: position 0..1023 over 300 deg, centre 511.5, deg = (step - 511.5) / 3.41.
- XL330-M077-T: 4096 steps per turn, deg = step * 360 / 4096.

Sim and real both report angles at these resolutions: the sim quantises its exact joint angles
through the same functions the real backend uses to decode servo registers.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

XL320_STEP_MIN = 0
XL320_STEP_MAX = 1023
XL320_CENTER_STEP = 511.5
XL320_STEPS_PER_DEG = 3.41  # 1023 steps / 300 deg

XL330_STEPS_PER_REV = 4096
XL330_STEPS_PER_DEG = XL330_STEPS_PER_REV / 360.0

# Speed registers (used by the sim's servo emulation and the real backend alike).
XL320_SPEED_RPM_PER_UNIT = 0.111  # register 32, "moving speed"; 0 means "no limit" (max speed)
XL320_TORQUE_LIMIT_MAX = 1023  # register 35, ~0.1 % of stall torque per unit


def xl320_step_to_deg(step: ArrayLike) -> NDArray[np.float64]:
    """XL-320 raw position step(s) to joint angle in degrees (0 deg at the centre step)."""
    return (np.asarray(step, dtype=np.float64) - XL320_CENTER_STEP) / XL320_STEPS_PER_DEG


def xl320_deg_to_step(angle_deg: ArrayLike) -> NDArray[np.int64]:
    """Joint angle(s) in degrees to the nearest valid XL-320 raw step (0..1023)."""
    steps = np.rint(np.asarray(angle_deg, dtype=np.float64) * XL320_STEPS_PER_DEG + XL320_CENTER_STEP)
    return np.clip(steps, XL320_STEP_MIN, XL320_STEP_MAX).astype(np.int64)


def xl320_step_to_rad(step: ArrayLike) -> NDArray[np.float64]:
    return np.deg2rad(xl320_step_to_deg(step))


def xl320_rad_to_step(angle_rad: ArrayLike) -> NDArray[np.int64]:
    return xl320_deg_to_step(np.rad2deg(angle_rad))


def xl330_step_to_deg(step: ArrayLike) -> NDArray[np.float64]:
    """XL330 encoder step(s) (any integer, multi-turn allowed) to an angle in [0, 360)."""
    s = np.mod(np.asarray(step, dtype=np.int64), XL330_STEPS_PER_REV)
    return s * (360.0 / XL330_STEPS_PER_REV)


def xl330_deg_to_step(angle_deg: ArrayLike) -> NDArray[np.int64]:
    """Angle in degrees (any value) to the nearest encoder step in 0..4095."""
    s = np.rint(np.asarray(angle_deg, dtype=np.float64) * XL330_STEPS_PER_DEG)
    return np.mod(s, XL330_STEPS_PER_REV).astype(np.int64)


def xl320_speed_raw_to_rad_s(speed_raw: int, no_load_rad_s: float) -> float:
    """Moving-speed register value to a speed cap in rad/s (0 = no cap: the no-load speed)."""
    if speed_raw <= 0:
        return no_load_rad_s
    return min(speed_raw * XL320_SPEED_RPM_PER_UNIT * 2.0 * np.pi / 60.0, no_load_rad_s)


def xl320_torque_raw_to_fraction(torque_raw: int) -> float:
    """Torque-limit register value to a fraction of stall torque (0..1)."""
    return float(np.clip(torque_raw, 0, XL320_TORQUE_LIMIT_MAX)) / XL320_TORQUE_LIMIT_MAX


def xl320_load_to_signed(raw: ArrayLike) -> NDArray[np.int64]:
    """Present Load (register 41: 0..1023 of the maximum torque, bit 10 set when it acts CW) as a
    signed number: negative for CW, -1023..1023."""
    r = np.asarray(raw, dtype=np.int64)
    return np.where(r & 1024, -(r & 1023), r & 1023)


XL320_WHEEL_MODE, XL320_JOINT_MODE = 1, 2  # Control Mode (register 11)


def xl320_wheel_ratio(speed_raw: int) -> float:
    """Wheel mode's Moving Speed (register 32: 0..1023 of the maximum output, bit 10 set turning CW,
    towards lower positions; the same encoding as Present Load) as a signed output ratio in [-1, 1]."""
    return float(xl320_load_to_signed(speed_raw)) / 1023.0


def wrap_deg(angle_deg: ArrayLike) -> NDArray[np.float64]:
    """Any angle to [0, 360)."""
    return np.mod(np.asarray(angle_deg, dtype=np.float64), 360.0)


def angular_distance_deg(a_deg: ArrayLike, b_deg: ArrayLike) -> NDArray[np.float64]:
    """Unsigned distance between two angles, the short way round the circle: in [0, 180]."""
    d = np.mod(np.asarray(a_deg, dtype=np.float64) - np.asarray(b_deg, dtype=np.float64), 360.0)
    return np.minimum(d, 360.0 - d)
