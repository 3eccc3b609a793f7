"""The servos' firmware as the twin emulates it: registers in, the actuators' setpoints, gains and
force ranges out (`ServoFirmware`, driven by `twin.sim.physics.ServoSim`).

Per servo (0..8 the XL-320 joints, 9 the XL330 under the valve), updated every control tick:
- joint mode: an internal setpoint moves towards the goal at the moving-speed limit (XL-320
  register 32, 0.111 rpm/unit, 0 = no limit); the position actuator tracks that setpoint;
- wheel mode (XL-320 Control Mode 1): register 32 is an output ratio, the actuator a DC motor at
  that duty (force = duty x stall torque, less the back-EMF damping); goal positions do nothing;
- the torque limit scales the actuator's force range (a fraction of stall torque);
- torque off: the actuator's gain and bias are zero (no force) and the joint keeps only its
  passive damping and friction; torque on adds the motor's back-EMF damping (stall torque /
  no-load speed), which with the force saturating at stall caps the speed at the no-load speed;
- the XL330 in position mode: on torque enable its position is re-ranged into one turn (0..4095)
  and goals are absolute within that turn, so a reset from 359 deg to 1 deg goes the long way
  round, as the real servo does.
Profiles are planned whenever a register changes (`plan`), so a control tick (`tick`) costs one
vector addition.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from twin.rig import N_JOINTS, RigConfig
from twin.sim.model import N_SERVOS, VALVE_INDEX
from twin.units import (
    XL320_JOINT_MODE,
    XL320_STEP_MAX,
    XL320_STEP_MIN,
    XL320_TORQUE_LIMIT_MAX,
    XL320_WHEEL_MODE,
    XL330_STEPS_PER_REV,
    xl320_speed_raw_to_rad_s,
    xl320_step_to_rad,
    xl320_torque_raw_to_fraction,
    xl320_wheel_ratio,
    xl330_step_to_deg,
)


class ServoFirmware:
    """The ten servos' registers and what they make the model's actuators do."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, rig: RigConfig, qadr: NDArray[np.int64],
                 vadr: NDArray[np.int64], control_dt_s: float, stall_nm: NDArray[np.float64],
                 no_load_rad_s: NDArray[np.float64], damping_passive: NDArray[np.float64],
                 damping_emf: NDArray[np.float64]) -> None:
        self.model, self.data, self.rig = model, data, rig
        self._qadr, self._vadr, self.control_dt_s = qadr, vadr, control_dt_s
        self._stall_nm, self._no_load_rad_s = stall_nm, no_load_rad_s
        self._damping_passive, self._damping_emf = damping_passive, damping_emf
        # Nominal actuator gains (kv already resolved from dampratio by the compiler) and ranges.
        self._gain0 = model.actuator_gainprm[:N_SERVOS, 0].copy()
        self._bias0 = model.actuator_biasprm[:N_SERVOS, :3].copy()
        self._ctrlrange0 = model.actuator_ctrlrange[:N_SERVOS].copy()
        self._ctrl = data.ctrl[:N_SERVOS]

    def reset(self, goal_rad: NDArray[np.float64]) -> None:
        """Power-up as the rig leaves it after connecting: joint mode, the rig's torque and speed
        limits, joints powered at `goal_rad` (the present pose), the valve servo unpowered."""
        self.goal = np.array(goal_rad, dtype=np.float64)
        self.setpoint = self.goal.copy()
        self.torque_on = np.zeros(N_SERVOS, dtype=bool)
        self.wheel = np.zeros(N_SERVOS, dtype=bool)  # XL-320 Control Mode 1 (see set_control_mode)
        self.speed_raw = np.zeros(N_SERVOS, dtype=np.int64)  # register 32 as written
        self.force_frac = np.ones(N_SERVOS)
        self.ramp_rad = np.full(N_SERVOS, np.inf)  # setpoint change per control tick
        self.valve_turn_rad = 0.0
        # The planned profile (see plan): per-tick setpoint change, the tick on which each servo
        # arrives (inf: not moving), the tick counter and the next arrival.
        self.step = np.zeros(N_SERVOS)
        self.arrive_tick = np.full(N_SERVOS, np.inf)
        self.tick_count = 0
        self.next_arrival = math.inf
        for i in range(N_JOINTS):
            self.set_control_mode(i, XL320_JOINT_MODE)
            self.set_torque_limit_raw(i, self.rig.torque_limit_raw)
            self.set_moving_speed_raw(i, self.rig.speed_limit_raw)
            self.set_torque_enabled(i, True)
        self.ramp_rad[VALVE_INDEX] = self._no_load_rad_s[VALVE_INDEX] * self.control_dt_s  # profile velocity 0
        self.set_force_range(VALVE_INDEX)
        self.set_torque_enabled(VALVE_INDEX, False)
        self._ctrl[:] = self.setpoint

    def tick(self) -> None:
        """One control tick of a running profile: every setpoint one step on (the caller checks
        `next_arrival < inf` first, so that a tick without a profile costs nothing)."""
        self.tick_count += 1
        self.setpoint += self.step
        if self.tick_count >= self.next_arrival:
            self.arrive()
        self._ctrl[:] = self.setpoint

    def torque_enabled(self, index: int) -> bool:
        return bool(self.torque_on[self.index(index)])

    def set_goal_steps(self, steps: ArrayLike) -> None:
        """Goal positions of the 9 joints, XL-320 raw steps (clamped into the rig's limits)."""
        s = np.asarray(steps)
        if s.shape != (N_JOINTS,):
            raise ValueError(f"expected {N_JOINTS} joint goals, got shape {s.shape}")
        goal = xl320_step_to_rad(self.rig.clamp_steps(s))  # NaN: ValueError; 1e30: the top end
        joints = ~self.wheel[:N_JOINTS]  # in wheel mode a goal position does nothing
        self.goal[:N_JOINTS][joints] = goal[joints]
        self.plan()

    def set_goal_step(self, index: int, step: int) -> None:
        """One servo's goal: XL-320 steps (0..1023, clamped to the rig's limits) or, for the valve
        servo, an XL330 step (0..4095) within the turn it was in at torque enable."""
        i = self.index(index)
        if not np.isfinite(step):
            raise ValueError(f"goal position of servo {index} must be a finite number, got {step}")
        if i == VALVE_INDEX:
            if not 0 <= int(step) < XL330_STEPS_PER_REV:
                raise ValueError(f"XL330 goal position must be 0..{XL330_STEPS_PER_REV - 1}, got {step}")
            self.goal[i] = self.valve_turn_rad + math.radians(float(xl330_step_to_deg(int(step))))
        else:
            if not XL320_STEP_MIN <= int(step) <= XL320_STEP_MAX:
                raise ValueError(f"XL-320 goal position must be {XL320_STEP_MIN}..{XL320_STEP_MAX}, got {step}")
            if self.wheel[i]:
                return  # in wheel mode a goal position does nothing
            lo, hi = self.rig.joint_min_step[i], self.rig.joint_max_step[i]
            self.goal[i] = float(xl320_step_to_rad(min(max(int(step), lo), hi)))
        self.plan()

    def plan(self) -> None:
        """Plan every servo's profile from its present setpoint to its goal: full moving speed
        (`ramp_rad` per tick) until the tick on which it arrives, where it lands on the goal
        exactly. Called whenever a goal, a speed limit or a torque enable changes, so that a
        control tick is one addition. A servo without torque runs no profile: its setpoint is
        its goal (it produces no force either way) and it never keeps the sim's `at_rest()` waiting."""
        off = ~self.torque_on
        self.setpoint[off] = self.goal[off]
        d = self.goal - self.setpoint
        dist = np.abs(d)
        ticks = np.ceil(dist / self.ramp_rad)  # inf ramp (no limit): 0 ticks, arrives on the next
        ticks = np.where(dist > 0, np.maximum(ticks, 1.0), np.inf)
        self.step = np.sign(d) * np.minimum(dist, self.ramp_rad)
        self.arrive_tick = self.tick_count + ticks
        self.next_arrival = float(self.arrive_tick.min())

    def set_torque_enabled(self, index: int, enabled: bool) -> None:
        """Torque on: the servo holds its present position until a new goal arrives. Off: no
        actuator force, only the passive gearbox damping and friction remain."""
        i = self.index(index)
        m, d = self.model, self.data
        on = bool(enabled)
        if on and not self.torque_on[i] and not self.wheel[i]:
            q = float(d.qpos[self._qadr[i]])
            if i == VALVE_INDEX:
                self.valve_turn_rad = 2.0 * math.pi * math.floor(q / (2.0 * math.pi))
            self.goal[i] = self.setpoint[i] = q
            d.ctrl[i] = q
        self.torque_on[i] = on
        self.plan()
        self.set_gains(i)

    def set_gains(self, i: int) -> None:
        """The actuator of servo i as its mode and torque say: joint mode a position servo (the
        model's gains), wheel mode an output ratio (force = ctrl x stall torque, ctrl in [-1, 1],
        less the back-EMF damping: a DC motor at that duty), torque off no force at all."""
        m, on, wheel = self.model, bool(self.torque_on[i]), bool(self.wheel[i])
        m.actuator_gainprm[i, 0] = (self._stall_nm[i] if wheel else self._gain0[i]) if on else 0.0
        m.actuator_biasprm[i, :3] = self._bias0[i] if on and not wheel else 0.0
        m.actuator_ctrlrange[i] = (-1.0, 1.0) if wheel else self._ctrlrange0[i]
        m.dof_damping[self._vadr[i]] = self._damping_passive[i] + (self._damping_emf[i] if on else 0.0)

    def set_control_mode(self, index: int, mode: int) -> None:
        """XL-320 Control Mode (register 11): 2 joint (position control), 1 wheel (endless turn:
        register 32 is an output ratio, 0..1023 turning CCW, i.e. towards higher positions,
        1024..2047 CW, 0.1 % per unit; e-Manual "Moving Speed(32)"). Back in joint mode the servo
        holds where it is. The rig writes it only with torque off (EEPROM); the twin does not check."""
        i = self.index(index)
        if i == VALVE_INDEX:
            raise ValueError("the XL330 valve servo runs in position mode only in the twin")
        if int(mode) not in (XL320_WHEEL_MODE, XL320_JOINT_MODE):
            raise ValueError(f"XL-320 Control Mode must be {XL320_WHEEL_MODE} (wheel) or {XL320_JOINT_MODE} (joint), got {mode}")
        wheel = int(mode) == XL320_WHEEL_MODE
        if wheel == self.wheel[i]:
            return
        self.wheel[i] = wheel
        if wheel:
            self.goal[i] = self.setpoint[i] = xl320_wheel_ratio(int(self.speed_raw[i]))
        else:
            self.goal[i] = self.setpoint[i] = float(self.data.qpos[self._qadr[i]])
        self.data.ctrl[i] = self.setpoint[i]
        self.plan()
        self.set_gains(i)

    def set_torque_limit_raw(self, index: int, raw: int) -> None:
        """XL-320 register 35 (0..1023, fraction of stall torque). The XL330 has none."""
        i = self.index(index)
        if i == VALVE_INDEX:
            raise ValueError("the XL330 valve servo has no torque-limit register (XL-320 register 35)")
        if not 0 <= int(raw) <= XL320_TORQUE_LIMIT_MAX:
            raise ValueError(f"torque limit must be 0..{XL320_TORQUE_LIMIT_MAX}, got {raw}")
        self.force_frac[i] = xl320_torque_raw_to_fraction(int(raw))
        self.set_force_range(i)

    def set_moving_speed_raw(self, index: int, raw: int) -> None:
        """XL-320 register 32: in joint mode 0..1023, 0.111 rpm/unit, 0 = no limit (the motor's
        no-load speed); in wheel mode 0..2047, the output ratio and its direction (set_control_mode)."""
        i = self.index(index)
        if i == VALVE_INDEX:
            raise ValueError("the sim's XL330 runs at profile velocity 0 (no limit); register 32 is the XL-320's")
        top = 2047 if self.wheel[i] else 1023
        if not 0 <= int(raw) <= top:
            raise ValueError(f"moving speed must be 0..{top} in {'wheel' if self.wheel[i] else 'joint'} mode, got {raw}")
        self.speed_raw[i] = int(raw)
        if self.wheel[i]:
            self.goal[i] = self.setpoint[i] = xl320_wheel_ratio(int(raw))
            self.data.ctrl[i] = self.setpoint[i]
            self.plan()
            return
        self.ramp_rad[i] = xl320_speed_raw_to_rad_s(int(raw), float(self._no_load_rad_s[i])) * self.control_dt_s
        self.plan()

    def set_force_range(self, i: int) -> None:
        f = self.force_frac[i] * self._stall_nm[i]
        self.model.actuator_forcerange[i] = (-f, f)

    def index(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < N_SERVOS:
            raise ValueError(f"servo index must be 0..{N_SERVOS - 1} (9 = valve), got {index}")
        return i

    def arrive(self) -> None:
        arrived = self.arrive_tick <= self.tick_count
        self.setpoint[arrived] = self.goal[arrived]
        self.step[arrived] = 0.0
        self.arrive_tick[arrived] = np.inf
        self.next_arrival = float(self.arrive_tick.min())
