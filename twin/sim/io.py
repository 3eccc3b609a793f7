"""The twin's servo I/O (`SimServoIO`, over `ServoSim`) and the randomised episode's wrappers.

`SimBackend` composes them, innermost first: the servos' emulation, then reading noise, then
action latency (twin.sim.randomize draws both per episode). Readings are quantised exactly as the
servos report them (XL-320 and XL330 steps).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from twin.rig import N_JOINTS
from twin.servo_io import ServoIO, ServoIOWrapper
from twin.sim.physics import VALVE_INDEX, ServoSim
from twin.units import XL320_STEP_MAX, XL320_STEP_MIN, XL330_STEPS_PER_REV, xl330_deg_to_step


class SimServoIO:
    """ServoIO over the MuJoCo twin: goals and readings in servo steps, simulated time."""

    def __init__(self, sim: ServoSim) -> None:
        self.sim = sim
        self._data = sim.data

    def write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        self.sim.set_goal_steps(goal_step)

    def write_moving_speeds_raw(self, speed_raw: NDArray[np.int64]) -> None:
        for i, raw in enumerate(np.asarray(speed_raw).tolist()):
            self.sim.set_moving_speed_raw(i, int(raw))

    def read_joint_steps(self) -> NDArray[np.int64]:
        return self.sim.joint_steps()

    def read_valve_step(self) -> int:
        return self.sim.valve_step()

    def set_valve_torque(self, enabled: bool) -> None:
        self.sim.set_torque_enabled(VALVE_INDEX, enabled)

    def write_valve_goal_deg(self, angle_deg: float) -> None:
        self.sim.set_goal_step(VALVE_INDEX, int(xl330_deg_to_step(angle_deg)))

    def read_joint_loads(self) -> NDArray[np.int64]:
        """What the XL-320s' Present Load reports: the actuator torque over the stall torque x 1023."""
        tau = self.sim.torques_nm()[:N_JOINTS]
        return np.clip(np.rint(tau / self.sim.stall_torque_nm[:N_JOINTS] * 1023), -1023, 1023).astype(np.int64)

    def now_s(self) -> float:
        return self._data.time

    def wait_s(self, duration_s: float) -> None:
        self.sim.advance(duration_s)

    def at_rest(self) -> bool:
        return self.sim.at_rest()


class ReadingNoise(ServoIOWrapper):
    """Uniform integer noise of +-`joint_step` / +-`valve_step` on every reading, from `rng`."""

    def __init__(self, inner: ServoIO, rng: np.random.Generator, joint_step: int, valve_step: int) -> None:
        super().__init__(inner)
        self.rng, self.joint_step, self.valve_step = rng, int(joint_step), int(valve_step)

    def read_joint_steps(self) -> NDArray[np.int64]:
        steps = self.inner.read_joint_steps()
        if not self.joint_step:
            return steps
        n = self.joint_step
        return np.clip(steps + self.rng.integers(-n, n + 1, size=N_JOINTS), XL320_STEP_MIN, XL320_STEP_MAX)

    def read_valve_step(self) -> int:
        step = self.inner.read_valve_step()
        if not self.valve_step:
            return step
        return int((step + int(self.rng.integers(-self.valve_step, self.valve_step + 1))) % XL330_STEPS_PER_REV)


class ActionLatency(ServoIOWrapper):
    """Goals and speeds take effect `polls` control ticks (of `tick_s`) after they are written, in
    the order they were written."""

    def __init__(self, inner: ServoIO, polls: int, tick_s: float) -> None:
        super().__init__(inner)
        self.polls, self.tick_s = int(polls), float(tick_s)
        self._pending: list[tuple[int, Callable[[NDArray[np.int64]], None], NDArray[np.int64]]] = []
        self._clock = 0

    def write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        self._pending.append((self._clock + self.polls, self.inner.write_goal_steps, np.array(goal_step)))

    def write_moving_speeds_raw(self, speed_raw: NDArray[np.int64]) -> None:
        self._pending.append((self._clock + self.polls, self.inner.write_moving_speeds_raw, np.array(speed_raw)))

    def wait_s(self, duration_s: float) -> None:
        for _ in range(round(duration_s / self.tick_s) or 1):
            self.inner.wait_s(self.tick_s)
            self._clock += 1
            while self._pending and self._pending[0][0] <= self._clock:
                _, write, value = self._pending.pop(0)
                write(value)

    def at_rest(self) -> bool:
        return not self._pending and self.inner.at_rest()
