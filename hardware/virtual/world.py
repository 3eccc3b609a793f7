"""What the virtual rig's servos need from the world behind them: the `ServoWorld` protocol.

The emulated firmware (hardware.virtual.servo) reads and writes only through this protocol, so
the same wire-level rig runs over the MuJoCo twin (`ServoSimWorld`, the default, an adapter to
`twin.sim.physics.ServoSim`) or over the `KinematicWorld` stand-in (a first-order servo model
without contacts, for protocol-only checks where physics would only cost time).

Servo indices: 0..8 are the XL-320 joints in servo-ID order (RigConfig.joint_ids), 9 is the
XL330-M077 valve servo. Raw units everywhere (XL-320 / XL330 steps, register values).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from hardware.control_table import XL320_NO_LOAD_RAD_S, XL320_STALL_NM, XL330_NO_LOAD_RAD_S, XL330_STALL_NM
from twin.rig import N_JOINTS, RigConfig
from twin.units import (
    XL320_STEP_MAX,
    XL320_WHEEL_MODE,
    XL320_STEPS_PER_DEG,
    XL330_STEPS_PER_REV,
    xl320_speed_raw_to_rad_s,
    xl320_torque_raw_to_fraction,
    xl320_wheel_ratio,
)

N_SERVOS = N_JOINTS + 1
VALVE_INDEX = N_JOINTS



@runtime_checkable
class ServoWorld(Protocol):
    """The physical side of 10 servos, in raw units."""

    @property
    def time_s(self) -> float: ...

    def reset(self) -> None: ...

    def advance(self, duration_s: float) -> None: ...

    def at_rest(self) -> bool: ...

    def set_goal_step(self, index: int, step: int) -> None: ...

    def set_torque_enabled(self, index: int, enabled: bool) -> None: ...

    def set_torque_limit_raw(self, index: int, raw: int) -> None: ...

    def set_moving_speed_raw(self, index: int, raw: int) -> None: ...

    def set_control_mode(self, index: int, mode: int) -> None: ...

    def joint_steps(self) -> NDArray[np.int64]: ...

    def valve_step(self) -> int: ...

    def velocities_rad_s(self) -> NDArray[np.float64]: ...

    def torques_nm(self) -> NDArray[np.float64]: ...

    @property
    def stall_torque_nm(self) -> NDArray[np.float64]: ...


class KinematicWorld:
    """A contact-free stand-in: each powered servo slews towards its goal at its speed limit.

    The valve (index 9) only moves while its torque is on; it never turns by itself. Used for
    protocol tests that do not need MuJoCo and as the fallback when the twin is not installed.
    """

    def __init__(self, rig: RigConfig | None = None, valve_start_step: int = 0) -> None:
        self.rig = rig or RigConfig()
        self._valve_start = int(valve_start_step)
        self.reset()

    @property
    def time_s(self) -> float:
        return self._t

    def reset(self) -> None:
        self._t = 0.0
        self._pos = np.zeros(N_SERVOS)
        self._pos[:N_JOINTS] = np.asarray(self.rig.home_step, dtype=float)
        self._pos[VALVE_INDEX] = float(self._valve_start)
        self._goal = self._pos.copy()
        self._torque = np.zeros(N_SERVOS, dtype=bool)
        self._torque_frac = np.ones(N_SERVOS)
        self._speed_raw = np.zeros(N_SERVOS, dtype=np.int64)
        self._wheel = np.zeros(N_SERVOS, dtype=bool)
        self._vel = np.zeros(N_SERVOS)

    def _max_step_per_s(self, i: int) -> float:
        if i == VALVE_INDEX:
            return XL330_NO_LOAD_RAD_S * XL330_STEPS_PER_REV / (2 * np.pi)
        rad_s = xl320_speed_raw_to_rad_s(int(self._speed_raw[i]), XL320_NO_LOAD_RAD_S)
        return float(np.rad2deg(rad_s) * XL320_STEPS_PER_DEG)

    def advance(self, duration_s: float) -> None:
        if duration_s <= 0:
            return
        before = self._pos.copy()
        for i in range(N_SERVOS):
            if not self._torque[i] or self._torque_frac[i] <= 0:
                continue
            if self._wheel[i]:  # an output ratio of the no-load speed
                rate = xl320_wheel_ratio(int(self._speed_raw[i])) * np.rad2deg(XL320_NO_LOAD_RAD_S) * XL320_STEPS_PER_DEG
                lo, hi = self.rig.joint_min_step[i], self.rig.joint_max_step[i]  # the twin's hard stops
                self._pos[i] = np.clip(self._pos[i] + rate * duration_s, lo, hi)
                continue
            err = self._goal[i] - self._pos[i]
            step = np.clip(err, -self._max_step_per_s(i) * duration_s, self._max_step_per_s(i) * duration_s)
            self._pos[i] += step
        self._vel = (self._pos - before) / duration_s
        self._t += duration_s

    def at_rest(self) -> bool:
        return bool(np.all(np.abs(self._vel) < 1e-9))

    def set_goal_step(self, index: int, step: int) -> None:
        self._goal[index] = float(step)

    def set_torque_enabled(self, index: int, enabled: bool) -> None:
        self._torque[index] = bool(enabled)
        if not enabled:
            self._vel[index] = 0.0

    def set_torque_limit_raw(self, index: int, raw: int) -> None:
        self._torque_frac[index] = xl320_torque_raw_to_fraction(raw)

    def set_moving_speed_raw(self, index: int, raw: int) -> None:
        self._speed_raw[index] = int(raw)

    def set_control_mode(self, index: int, mode: int) -> None:
        self._wheel[index] = int(mode) == XL320_WHEEL_MODE
        self._goal[index] = self._pos[index]  # back in joint mode: hold where it is

    def joint_steps(self) -> NDArray[np.int64]:
        return np.clip(np.rint(self._pos[:N_JOINTS]), 0, XL320_STEP_MAX).astype(np.int64)

    def valve_step(self) -> int:
        return int(np.rint(self._pos[VALVE_INDEX]))

    def velocities_rad_s(self) -> NDArray[np.float64]:
        out = self._vel.copy()
        out[:N_JOINTS] = np.deg2rad(out[:N_JOINTS] / XL320_STEPS_PER_DEG)
        out[VALVE_INDEX] = out[VALVE_INDEX] * 2 * np.pi / XL330_STEPS_PER_REV
        return out

    def torques_nm(self) -> NDArray[np.float64]:
        return np.zeros(N_SERVOS)

    @property
    def stall_torque_nm(self) -> NDArray[np.float64]:
        return np.array([XL320_STALL_NM] * N_JOINTS + [XL330_STALL_NM])  # the datasheets'; it exerts none
