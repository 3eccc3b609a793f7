"""The servo I/O a `ServoBackend` steps over, and the wrappers that compose around it.

`ServoIO` is the small protocol both the twin's servo emulation (`twin.sim.io.SimServoIO`) and the
Dynamixel rig (`hardware.rig_io.DynamixelIO`) implement: raw goal writes and position reads in
servo steps, the valve's torque and goal, and a clock (simulated time in the twin, wall time on the
rig). What is added to a rig's I/O without changing it (reading noise, action latency, a poll log,
a camera) is a `ServoIOWrapper` around it, as a Gymnasium wrapper wraps an env: the backend states
the order it composes them in (`ServoBackend.set_io`, `ServoBackend.add_io_wrapper`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


class ServoIO(Protocol):
    """Raw servo I/O in Dynamixel units (XL-320 steps for the joints, XL330 steps for the valve)."""

    def write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        """Send 9 raw goal positions (already clamped) in one write."""

    def write_moving_speeds_raw(self, speed_raw: NDArray[np.int64]) -> None:
        """Send the 9 joints' Moving Speed (XL-320 register 32, 1..1023 x 0.111 rpm) in one write."""

    def read_joint_steps(self) -> NDArray[np.int64]:
        """Read the 9 present raw positions."""

    def read_valve_step(self) -> int:
        """The XL330 encoder's present position (any integer; multi-turn values are wrapped)."""

    def set_valve_torque(self, enabled: bool) -> None:
        """Torque on (the XL330 holds and drives the valve) or off (the valve turns freely)."""

    def write_valve_goal_deg(self, angle_deg: float) -> None:
        """Command the XL330 to an absolute angle in [0, 360)."""

    def read_joint_loads(self) -> NDArray[np.int64] | None:
        """The 9 joints' present load in signed XL-320 load units; None where it is not read."""

    def now_s(self) -> float:
        """The clock: wall time on the rig, simulated time in the twin."""

    def wait_s(self, duration_s: float) -> None:
        """Let `duration_s` pass: sleep on the rig, integrate the physics in the twin."""

    def at_rest(self) -> bool:
        """True when waiting longer cannot change anything (the twin knows; the rig says False)."""


class ServoIOWrapper:
    """A ServoIO that passes every call to `inner`; a subclass overrides what it adds to."""

    def __init__(self, inner: ServoIO) -> None:
        self.inner = inner

    def write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        self.inner.write_goal_steps(goal_step)

    def write_moving_speeds_raw(self, speed_raw: NDArray[np.int64]) -> None:
        self.inner.write_moving_speeds_raw(speed_raw)

    def read_joint_steps(self) -> NDArray[np.int64]:
        return self.inner.read_joint_steps()

    def read_valve_step(self) -> int:
        return self.inner.read_valve_step()

    def set_valve_torque(self, enabled: bool) -> None:
        self.inner.set_valve_torque(enabled)

    def write_valve_goal_deg(self, angle_deg: float) -> None:
        self.inner.write_valve_goal_deg(angle_deg)

    def read_joint_loads(self) -> NDArray[np.int64] | None:
        return self.inner.read_joint_loads()

    def now_s(self) -> float:
        return self.inner.now_s()

    def wait_s(self, duration_s: float) -> None:
        self.inner.wait_s(duration_s)

    def at_rest(self) -> bool:
        return self.inner.at_rest()


class AfterWait(ServoIOWrapper):
    """Calls `hook(duration_s)` after every wait: a camera's frame clock, a benchmark's counter."""

    def __init__(self, inner: ServoIO, hook: Callable[[float], None]) -> None:
        super().__init__(inner)
        self.hook = hook

    def wait_s(self, duration_s: float) -> None:
        self.inner.wait_s(duration_s)
        self.hook(duration_s)


IOWrapperFactory = Callable[[ServoIO], ServoIO]
