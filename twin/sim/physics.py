"""`ServoSim`: the MuJoCo twin with the servos' firmware emulated, in raw servo units.

Used by `twin.sim.backend.SimBackend` and by the virtual rig (hardware.virtual), so it speaks the
servos' language: goal positions in raw steps, torque enable, XL-320 torque limit (register 35)
and moving speed (register 32), quantised present positions.

Servo index 0..8 = the XL-320 joints in servo-ID order (twin.rig.JOINT_NAMES), 9 = the
XL330-M077 under the valve. Actuator i of the model drives servo i (checked on load).

Firmware emulation, per servo, updated every `control_interval_steps` physics steps (10 ms):
- the firmware moves an internal setpoint towards the goal at the moving-speed limit (XL-320
  register 32, 0.111 rpm/unit, 0 = no limit); the position actuator tracks that setpoint;
- the torque limit scales the actuator's force range (a fraction of stall torque);
- torque off: the actuator's gain and bias are zero (no force) and the joint keeps only its
  passive damping and friction; torque on adds the motor's back-EMF damping (stall torque /
  no-load speed), which with the force saturating at stall caps the speed at the no-load speed;
- the XL330 in position mode: on torque enable its position is re-ranged into one turn
  (0..4095) and goals are absolute within that turn, so a reset from 359 deg to 1 deg goes the
  long way round, as the real servo does.
Profiles are planned whenever a register changes (`_plan`), so a control tick costs one vector
addition; the env's overhead over the raw physics stays small (benchmarks/env_speed.py).
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from twin.rig import JOINT_NAMES, N_JOINTS, RigConfig
from twin.sim.model import (
    ACTUATOR_NAMES,
    N_SERVOS,
    VALVE_ACTUATOR,
    VALVE_INDEX,
    VALVE_JOINT,
    load_model,
    numeric,
)
from twin.sensing import TOUCH_SENSOR_NAMES
from twin.sim.render import Camera
from twin.units import (
    XL320_CENTER_STEP,
    XL320_STEP_MAX,
    XL320_STEP_MIN,
    XL320_STEPS_PER_DEG,
    XL320_TORQUE_LIMIT_MAX,
    XL330_STEPS_PER_REV,
    xl320_rad_to_step,
    xl320_speed_raw_to_rad_s,
    xl320_step_to_rad,
    xl320_torque_raw_to_fraction,
    xl330_deg_to_step,
    xl330_step_to_deg,
)

if TYPE_CHECKING:
    from twin.sim.overlay import ParamOverlay

log = logging.getLogger(__name__)


# at_rest(): below these, nothing visible changes any more (0.01 rad/s is 0.6 deg/s; a position
# servo that slow is within a fraction of a raw step of its equilibrium).
REST_SPEED_RAD_S = 0.01
REST_ACCEL_RAD_S2 = 1.0
SETTLE_TICKS_MAX = 100  # reset() settles for at most 1 s of simulated time

# twin.units.xl320_rad_to_step, with its constants and in its order of operations (degrees, then
# steps, then rint), in plain Python: for 9 numbers that is cheaper than numpy's per-call overhead on
# the per-poll hot path. tests/test_sim_physics.py checks that both give the same steps. The clip
# to 0..1023 is skipped when the rig's limits keep every joint more than CLIP_MARGIN_STEPS (9 deg)
# inside that range: the joint-limit constraint never lets a joint overshoot that far.
_DEG_PER_RAD = 180.0 / math.pi  # numpy's rad2deg factor
CLIP_MARGIN_STEPS = 30
WHEEL_MODE, JOINT_MODE = 1, 2  # XL-320 Control Mode (register 11)


class ServoSim:
    """The gripper and valve in MuJoCo, driven like ten Dynamixel servos.

    Capabilities (all in raw servo units unless the name says otherwise):
      reset(valve_angle_rad=0.0)          joints at home and at rest, rig's torque/speed limits
      set_goal_steps(steps) / set_goal_step(i, step)
      set_torque_enabled(i, on), set_torque_limit_raw(i, raw), set_speed_limit_raw(i, raw),
      set_control_mode(i, mode)           XL-320 joint (2) or wheel (1) mode
      joint_steps() -> (9,) int           present positions, XL-320 steps
      valve_step() -> int                 present position, XL330 steps in 0..4095
      velocities_rad_s() -> (10,)         present speeds;  torques_nm() -> (10,) actuator torques
      advance(duration_s)                 integrate physics with the firmware ticking every 10 ms
      at_rest() -> bool                   nothing moves and every profile has reached its goal
      render(width, height, camera)       RGB image (uint8, H x W x 3)
    """

    N_SERVOS = N_SERVOS
    VALVE_INDEX = VALVE_INDEX

    def __init__(self, model_path: Path | str | None = None, rig: RigConfig | None = None,
                 params: "ParamOverlay | Mapping[str, Any] | str | Path | None" = None) -> None:
        """`params`: a parameter overlay (twin.sim.overlay: a TOML path or a mapping of the
        parameter file's schema) applied to the model in memory; None is the nominal twin."""
        from twin.sim.overlay import ParamOverlay

        self.rig = rig or RigConfig()
        self.params = ParamOverlay.load(params)
        self.model = load_model(model_path, self.params)
        self.data = mujoco.MjData(self.model)
        m = self.model
        jids = [m.joint(n).id for n in (*JOINT_NAMES, VALVE_JOINT)]
        self._qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self._vadr = np.array([m.jnt_dofadr[j] for j in jids])
        self._joint_qadr = self._qadr[:N_JOINTS]
        self._valve_qadr = int(self._qadr[VALVE_INDEX])
        # Views (no copies, no fancy indexing) where the servos' dofs are contiguous, as generated.
        self._joint_q = _view(self.data.qpos, self._joint_qadr)
        self._servo_v = _view(self.data.qvel, self._vadr)
        self._servo_a = _view(self.data.qacc, self._vadr)
        self._ctrl = self.data.ctrl[:N_SERVOS]

        # The rig's limits are the only joint limits (the model's are the default rig's).
        lo = xl320_step_to_rad(self.rig.joint_min_step)
        hi = xl320_step_to_rad(self.rig.joint_max_step)
        for i in range(N_JOINTS):
            m.jnt_range[jids[i]] = (lo[i], hi[i])
            m.actuator_ctrlrange[i] = (lo[i], hi[i])
        self._ctrlrange0 = m.actuator_ctrlrange[:N_SERVOS].copy()
        self._home_rad = xl320_step_to_rad(self.rig.home_step)
        self._clip_steps = (
            min(self.rig.joint_min_step) - XL320_STEP_MIN < CLIP_MARGIN_STEPS
            or XL320_STEP_MAX - max(self.rig.joint_max_step) < CLIP_MARGIN_STEPS
        )

        self._stall_nm = numeric(m, "servo_stall_torque", N_SERVOS)
        self._no_load_rad_s = numeric(m, "servo_no_load_speed", N_SERVOS)
        self._damping_passive = numeric(m, "servo_damping_passive", N_SERVOS)
        self._damping_emf = numeric(m, "servo_damping_emf", N_SERVOS)
        self._substeps = int(numeric(m, "control_interval_steps", 1)[0])
        self.control_dt_s = self._substeps * m.opt.timestep
        # Nominal actuator gains (kv already resolved from dampratio by the compiler).
        self._gain0 = m.actuator_gainprm[:N_SERVOS, 0].copy()
        self._bias0 = m.actuator_biasprm[:N_SERVOS, :3].copy()
        self.camera = Camera(m)
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n) for n in TOUCH_SENSOR_NAMES]
        self._touch_adr = [int(m.sensor_adr[i]) for i in ids] if min(ids) >= 0 else None
        # Readings that lag the motion (bus.reading_delay): the positions of that many control
        # ticks ago. The default, no lag, keeps the per-poll methods as they are.
        self._delay_ticks = round(self.params.reading_delay_s() / self.control_dt_s) if self.params else 0
        self._history: collections.deque[NDArray[np.float64]] = collections.deque(maxlen=self._delay_ticks + 1)
        self.reset()

    # --- state -----------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Simulated time since the last reset (s)."""
        return float(self.data.time)

    def reset(self, valve_angle_rad: float = 0.0) -> None:
        """The state after the rig connects: joints at home and at rest, torque on at the rig's
        torque and speed limits, valve torque off at `valve_angle_rad`. Deterministic."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._joint_qadr] = self._home_rad
        d.qpos[self._valve_qadr] = float(valve_angle_rad)
        self._goal = np.zeros(N_SERVOS)
        self._goal[:N_JOINTS] = self._home_rad
        self._goal[VALVE_INDEX] = float(valve_angle_rad)
        self._setpoint = self._goal.copy()
        self._torque_on = np.zeros(N_SERVOS, dtype=bool)
        self._wheel = np.zeros(N_SERVOS, dtype=bool)  # XL-320 Control Mode 1 (see set_control_mode)
        self._speed_raw = np.zeros(N_SERVOS, dtype=np.int64)  # register 32 as written
        self._force_frac = np.ones(N_SERVOS)
        self._ramp_rad = np.full(N_SERVOS, np.inf)  # setpoint change per control tick
        self._valve_turn_rad = 0.0
        # The planned profile (see _plan): per-tick setpoint change, the tick on which each servo
        # arrives (inf: not moving), the tick counter and the next arrival.
        self._step = np.zeros(N_SERVOS)
        self._arrive_tick = np.full(N_SERVOS, np.inf)
        self._tick = 0
        self._next_arrival = math.inf
        for i in range(N_JOINTS):
            self.set_control_mode(i, JOINT_MODE)
            self.set_torque_limit_raw(i, self.rig.torque_limit_raw)
            self.set_speed_limit_raw(i, self.rig.speed_limit_raw)
            self.set_torque_enabled(i, True)
        self._ramp_rad[VALVE_INDEX] = self._no_load_rad_s[VALVE_INDEX] * self.control_dt_s  # profile velocity 0
        self._set_force_range(VALVE_INDEX)
        self.set_torque_enabled(VALVE_INDEX, False)
        d.ctrl[:N_SERVOS] = self._setpoint
        mujoco.mj_forward(m, d)
        # Let the servos take up their links' weight (a fraction of a step), then start the clock.
        for _ in range(SETTLE_TICKS_MAX):
            if self.at_rest():
                break
            self.advance(self.control_dt_s)
        d.time = 0.0
        self._history.clear()
        self._record()

    def _record(self) -> None:
        if self._delay_ticks:
            self._history.append(self.data.qpos[self._qadr].copy())

    # --- registers -------------------------------------------------------------------------------
    def set_goal_steps(self, steps: ArrayLike) -> None:
        """Goal positions of the 9 joints, XL-320 raw steps (clamped into the rig's limits)."""
        s = np.asarray(steps)
        if s.shape != (N_JOINTS,):
            raise ValueError(f"expected {N_JOINTS} joint goals, got shape {s.shape}")
        goal = xl320_step_to_rad(self.rig.clamp_steps(s))  # NaN: ValueError; 1e30: the top end
        joints = ~self._wheel[:N_JOINTS]  # in wheel mode a goal position does nothing
        self._goal[:N_JOINTS][joints] = goal[joints]
        self._plan()

    def set_goal_step(self, index: int, step: int) -> None:
        """One servo's goal: XL-320 steps (0..1023, clamped to the rig's limits) or, for the valve
        servo, an XL330 step (0..4095) within the turn it was in at torque enable."""
        i = self._index(index)
        if not np.isfinite(step):
            raise ValueError(f"goal position of servo {index} must be a finite number, got {step}")
        if i == VALVE_INDEX:
            if not 0 <= int(step) < XL330_STEPS_PER_REV:
                raise ValueError(f"XL330 goal position must be 0..{XL330_STEPS_PER_REV - 1}, got {step}")
            self._goal[i] = self._valve_turn_rad + math.radians(float(xl330_step_to_deg(int(step))))
        else:
            if not XL320_STEP_MIN <= int(step) <= XL320_STEP_MAX:
                raise ValueError(f"XL-320 goal position must be {XL320_STEP_MIN}..{XL320_STEP_MAX}, got {step}")
            if self._wheel[i]:
                return  # in wheel mode a goal position does nothing
            lo, hi = self.rig.joint_min_step[i], self.rig.joint_max_step[i]
            self._goal[i] = float(xl320_step_to_rad(min(max(int(step), lo), hi)))
        self._plan()

    def _plan(self) -> None:
        """Plan every servo's profile from its present setpoint to its goal: full moving speed
        (`_ramp_rad` per tick) until the tick on which it arrives, where it lands on the goal
        exactly. Called whenever a goal, a speed limit or a torque enable changes, so that a
        control tick is one addition. A servo without torque runs no profile: its setpoint is
        its goal (it produces no force either way) and it never keeps `at_rest()` waiting."""
        off = ~self._torque_on
        self._setpoint[off] = self._goal[off]
        d = self._goal - self._setpoint
        dist = np.abs(d)
        ticks = np.ceil(dist / self._ramp_rad)  # inf ramp (no limit): 0 ticks, arrives on the next
        ticks = np.where(dist > 0, np.maximum(ticks, 1.0), np.inf)
        self._step = np.sign(d) * np.minimum(dist, self._ramp_rad)
        self._arrive_tick = self._tick + ticks
        self._next_arrival = float(self._arrive_tick.min())

    def set_torque_enabled(self, index: int, enabled: bool) -> None:
        """Torque on: the servo holds its present position until a new goal arrives. Off: no
        actuator force, only the passive gearbox damping and friction remain."""
        i = self._index(index)
        m, d = self.model, self.data
        on = bool(enabled)
        if on and not self._torque_on[i] and not self._wheel[i]:
            q = float(d.qpos[self._qadr[i]])
            if i == VALVE_INDEX:
                self._valve_turn_rad = 2.0 * math.pi * math.floor(q / (2.0 * math.pi))
            self._goal[i] = self._setpoint[i] = q
            d.ctrl[i] = q
        self._torque_on[i] = on
        self._plan()
        self._set_gains(i)

    def _set_gains(self, i: int) -> None:
        """The actuator of servo i as its mode and torque say: joint mode a position servo (the
        model's gains), wheel mode an output ratio (force = ctrl x stall torque, ctrl in [-1, 1],
        less the back-EMF damping: a DC motor at that duty), torque off no force at all."""
        m, on, wheel = self.model, bool(self._torque_on[i]), bool(self._wheel[i])
        m.actuator_gainprm[i, 0] = (self._stall_nm[i] if wheel else self._gain0[i]) if on else 0.0
        m.actuator_biasprm[i, :3] = self._bias0[i] if on and not wheel else 0.0
        m.actuator_ctrlrange[i] = (-1.0, 1.0) if wheel else self._ctrlrange0[i]
        m.dof_damping[self._vadr[i]] = self._damping_passive[i] + (self._damping_emf[i] if on else 0.0)

    def set_control_mode(self, index: int, mode: int) -> None:
        """XL-320 Control Mode (register 11): 2 joint (position control), 1 wheel (endless turn:
        register 32 is an output ratio, 0..1023 turning CCW, i.e. towards higher positions,
        1024..2047 CW, 0.1 % per unit; e-Manual "Moving Speed(32)"). Back in joint mode the servo
        holds where it is. The rig writes it only with torque off (EEPROM); the twin does not check."""
        i = self._index(index)
        if i == VALVE_INDEX:
            raise ValueError("the XL330 valve servo runs in position mode only in the twin")
        if int(mode) not in (WHEEL_MODE, JOINT_MODE):
            raise ValueError(f"XL-320 Control Mode must be {WHEEL_MODE} (wheel) or {JOINT_MODE} (joint), got {mode}")
        wheel = int(mode) == WHEEL_MODE
        if wheel == self._wheel[i]:
            return
        self._wheel[i] = wheel
        if wheel:
            self._goal[i] = self._setpoint[i] = _wheel_duty(int(self._speed_raw[i]))
        else:
            self._goal[i] = self._setpoint[i] = float(self.data.qpos[self._qadr[i]])
        self.data.ctrl[i] = self._setpoint[i]
        self._plan()
        self._set_gains(i)

    def set_torque_limit_raw(self, index: int, raw: int) -> None:
        """XL-320 register 35 (0..1023, fraction of stall torque). The XL330 has none."""
        i = self._index(index)
        if i == VALVE_INDEX:
            raise ValueError("the XL330 valve servo has no torque-limit register (XL-320 register 35)")
        if not 0 <= int(raw) <= XL320_TORQUE_LIMIT_MAX:
            raise ValueError(f"torque limit must be 0..{XL320_TORQUE_LIMIT_MAX}, got {raw}")
        self._force_frac[i] = xl320_torque_raw_to_fraction(int(raw))
        self._set_force_range(i)

    def set_speed_limit_raw(self, index: int, raw: int) -> None:
        """XL-320 register 32: in joint mode 0..1023, 0.111 rpm/unit, 0 = no limit (the motor's
        no-load speed); in wheel mode 0..2047, the output ratio and its direction (set_control_mode)."""
        i = self._index(index)
        if i == VALVE_INDEX:
            raise ValueError("the sim's XL330 runs at profile velocity 0 (no limit); register 32 is the XL-320's")
        top = 2047 if self._wheel[i] else 1023
        if not 0 <= int(raw) <= top:
            raise ValueError(f"moving speed must be 0..{top} in {'wheel' if self._wheel[i] else 'joint'} mode, got {raw}")
        self._speed_raw[i] = int(raw)
        if self._wheel[i]:
            self._goal[i] = self._setpoint[i] = _wheel_duty(int(raw))
            self.data.ctrl[i] = self._setpoint[i]
            self._plan()
            return
        self._ramp_rad[i] = xl320_speed_raw_to_rad_s(int(raw), float(self._no_load_rad_s[i])) * self.control_dt_s
        self._plan()

    set_moving_speed_raw = set_speed_limit_raw  # the control table's name for register 32

    def _set_force_range(self, i: int) -> None:
        f = self._force_frac[i] * self._stall_nm[i]
        self.model.actuator_forcerange[i] = (-f, f)

    def _index(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < N_SERVOS:
            raise ValueError(f"servo index must be 0..{N_SERVOS - 1} (9 = valve), got {index}")
        return i

    # --- readings --------------------------------------------------------------------------------
    def joint_steps(self) -> NDArray[np.int64]:
        """Present positions of the 9 joints, XL-320 raw steps (quantised like the servos:
        `twin.units.xl320_rad_to_step`, evaluated without its per-call overhead); with a reading
        delay (`bus.reading_delay`), as they were that many whole control ticks ago."""
        if self._delay_ticks:
            return np.asarray(xl320_rad_to_step(self._history[0][:N_JOINTS]), dtype=np.int64)
        k, c = _DEG_PER_RAD, XL320_CENTER_STEP
        steps = [round(x * k * XL320_STEPS_PER_DEG + c) for x in self._joint_q.tolist()]  # round half even = rint
        if self._clip_steps:
            steps = [min(max(v, XL320_STEP_MIN), XL320_STEP_MAX) for v in steps]
        return np.array(steps, dtype=np.int64)

    def joint_angles_rad(self) -> NDArray[np.float64]:
        """Exact joint angles (rad), for tests and analysis; a servo reports `joint_steps()`."""
        return self.data.qpos[self._joint_qadr].copy()

    def valve_step(self) -> int:
        """Present position of the XL330 encoder, 0..4095 (12 bit, one turn); delayed as joint_steps()."""
        if self._delay_ticks:
            return int(xl330_deg_to_step(math.degrees(float(self._history[0][VALVE_INDEX]))))
        return int(xl330_deg_to_step(math.degrees(float(self.data.qpos[self._valve_qadr]))))

    def valve_angle_rad(self) -> float:
        """Exact, unwrapped valve angle (rad): counts whole turns, for tests and analysis."""
        return float(self.data.qpos[self._valve_qadr])

    def velocities_rad_s(self) -> NDArray[np.float64]:
        """Present speeds of the 10 servos (rad/s)."""
        return self.data.qvel[self._vadr].copy()

    @property
    def stall_torque_nm(self) -> NDArray[np.float64]:
        """The 10 servos' stall torques (N m), as the model gives them."""
        return self._stall_nm

    def torques_nm(self) -> NDArray[np.float64]:
        """Actuator torques of the 10 servos (N m): what the present-load registers report."""
        return self.data.actuator_force[:N_SERVOS].copy()

    def touch_n(self) -> NDArray[np.float64]:
        """The fingertip touch sensors (N, finger order): the normal forces of the contacts
        inside each fingertip's touch site (twin.sensing)."""
        if self._touch_adr is None:
            raise ValueError(f"this model has no fingertip touch sensors {TOUCH_SENSOR_NAMES}; "
                             "regenerate it with `python -m twin.modelgen`")
        return self.data.sensordata[self._touch_adr].copy()

    def torque_enabled(self, index: int) -> bool:
        return bool(self._torque_on[self._index(index)])

    # --- time --------------------------------------------------------------------------------------
    def render(self, width: int = 640, height: int = 480, camera: str = "overview") -> NDArray[np.uint8]:
        """An RGB picture of the present state (needs an OpenGL context: MUJOCO_GL=egl headless)."""
        return self.camera.render(self.data, width, height, camera)

    def close(self) -> None:
        self.camera.close()

    def advance(self, duration_s: float) -> None:
        """Integrate the physics for `duration_s` (rounded to whole 10 ms control ticks, at least
        one), the firmware moving each setpoint towards its goal once per tick."""
        if duration_s <= 0:
            return
        ticks = round(duration_s / self.control_dt_s) or 1
        for _ in range(ticks):
            if self._next_arrival < math.inf:  # a profile is running
                self._tick += 1
                self._setpoint += self._step
                if self._tick >= self._next_arrival:
                    self._arrive()
                self._ctrl[:] = self._setpoint
            mujoco.mj_step(self.model, self.data, nstep=self._substeps)
            if self._delay_ticks:
                self._record()

    def _arrive(self) -> None:
        arrived = self._arrive_tick <= self._tick
        self._setpoint[arrived] = self._goal[arrived]
        self._step[arrived] = 0.0
        self._arrive_tick[arrived] = np.inf
        self._next_arrival = float(self._arrive_tick.min())

    def at_rest(self) -> bool:
        """True when waiting changes nothing: every joint and the valve have stopped (speed and
        acceleration ~0) and every powered servo's profile has reached its goal."""
        if self._next_arrival < math.inf:
            return False
        v, a = self._servo_v, self._servo_a
        if np.dot(v, v) > REST_SPEED_RAD_S**2:
            return False
        return bool(np.dot(a, a) <= REST_ACCEL_RAD_S2**2)

def _wheel_duty(speed_raw: int) -> float:
    """Wheel mode's Moving Speed as a signed output ratio: bit 10 set turns CW (towards lower positions)."""
    magnitude = (speed_raw & 1023) / 1023.0
    return -magnitude if speed_raw & 1024 else magnitude


def _view(array: NDArray[np.float64], index: NDArray[np.int64]) -> NDArray[np.float64]:
    """`array[index]` as a live view (the indices must be contiguous)."""
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return array[index[0] : index[0] + len(index)]
    raise ValueError(
        "the servos' joints must be consecutive in the model (as twin.modelgen writes them); "
        "regenerate the model with `python -m twin.modelgen`"
    )


__all__ = ["ACTUATOR_NAMES", "N_SERVOS", "VALVE_INDEX", "ServoSim"]
