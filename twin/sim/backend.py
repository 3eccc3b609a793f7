"""`SimBackend`: the rig's backend interface over the MuJoCo twin (`ServoSim`).

The step semantics (write goals, poll every `rig.poll_interval_s` until within tolerance or the
timeout, end early once everything is at rest) and the valve-reset procedure are the shared
code in `twin.backend.ServoBackend`; this class supplies raw servo I/O and simulated time.
Readings are quantised exactly as the servos report them (XL-320 and XL330 steps).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from twin.backend import ServoBackend
from twin.rig import N_JOINTS, RigConfig
from twin.sim.overlay import ParamOverlay
from twin.sim.physics import VALVE_INDEX, ServoSim
from twin.sim.randomize import Draw, Randomization
from twin.units import XL320_STEP_MAX, XL320_STEP_MIN, XL330_STEPS_PER_REV, xl330_deg_to_step

log = logging.getLogger(__name__)

RANDOMIZE_STREAM = 0x52414E44  # keeps the randomisation's draws apart from any other use of a seed


class SimBackend(ServoBackend):
    """The MuJoCo twin behind the same interface as the real rig.

    Options: `params`, a parameter overlay (twin.sim.overlay: a TOML path or a mapping in the
    schema of models/gripper_params.toml) for a twin whose build differs from the nominal one;
    `randomize`, a domain randomisation (twin.sim.randomize: a TOML path, "default" or a mapping)
    drawn anew at every seeded episode around the overlay; unknown options are an error that
    lists the valid ones. The physics is
    deterministic: the same calls from the same state give the same readings, and `seed()`
    restarts from the connect state.
    """

    OPTIONS: tuple[str, ...] = ("params", "randomize")
    steps_may_fault = False  # raw I/O is in memory: no lost packets, no error bits
    simulates = True

    def __init__(self, rig: RigConfig | None = None, model_path: Path | str | None = None, **options: Any) -> None:
        unknown = set(options) - set(self.OPTIONS)
        if unknown:
            raise ValueError(
                f"unknown sim backend option(s) {sorted(unknown)}; valid: "
                f"{', '.join(('rig', 'model_path', *self.OPTIONS))}"
            )
        super().__init__(rig)
        self._model_path = model_path
        self.params = ParamOverlay.load(options.get("params"))
        self.randomization = Randomization.load(options.get("randomize"))
        self.randomization.check(self.params)  # every draw a build the twin can have, or an error now
        self.draw: Draw | None = None  # the present episode's randomisation (set by seed())
        self._seed: int | None = None
        self._build(self.params, None)
        self.reset_state()

    def _build(self, params: ParamOverlay | dict, draw: Draw | None) -> None:
        """A ServoSim with `params`, and the hooks ServoBackend polls every 10 ms bound straight to
        it: the step loop runs ~150 polls per environment step, so each saved call matters
        (benchmarks/env_speed.py). A randomised episode's reading noise and action latency wrap them."""
        old = getattr(self, "sim", None)
        self.sim = ServoSim(model_path=self._model_path, rig=self.rig, params=params)
        if old is not None:
            old.close()
        sim = self.sim
        self._read_joint_steps = sim.joint_steps  # type: ignore[method-assign]
        self._read_valve_step = sim.valve_step  # type: ignore[method-assign]
        self._write_goal_steps = sim.set_goal_steps  # type: ignore[method-assign]
        self._now_s = functools.partial(getattr, sim.data, "time")  # type: ignore[method-assign]
        self._wait_s = sim.advance  # type: ignore[method-assign]
        self._at_rest = sim.at_rest  # type: ignore[method-assign]
        if draw is None:
            return
        noise = np.random.default_rng(draw.noise_seed)
        if draw.joint_noise_step:
            n = draw.joint_noise_step

            def noisy_joints() -> NDArray[np.int64]:
                return np.clip(sim.joint_steps() + noise.integers(-n, n + 1, size=9), XL320_STEP_MIN, XL320_STEP_MAX)

            self._read_joint_steps = noisy_joints  # type: ignore[method-assign]
        if draw.valve_noise_step:
            nv = draw.valve_noise_step

            def noisy_valve() -> int:
                return int((sim.valve_step() + int(noise.integers(-nv, nv + 1))) % XL330_STEPS_PER_REV)

            self._read_valve_step = noisy_valve  # type: ignore[method-assign]
        if draw.latency_polls:
            self._delay_goals(draw.latency_polls)

    def _delay_goals(self, polls: int) -> None:
        """Goals take effect `polls` control ticks after they are written (an action latency)."""
        sim, tick = self.sim, self.sim.control_dt_s
        pending: list[tuple[int, NDArray[np.int64]]] = []
        clock = [0]

        def write(goal: NDArray[np.int64]) -> None:
            pending.append((clock[0] + polls, np.array(goal)))

        def wait(duration_s: float) -> None:
            for _ in range(round(duration_s / tick) or 1):
                sim.advance(tick)
                clock[0] += 1
                while pending and pending[0][0] <= clock[0]:
                    sim.set_goal_steps(pending.pop(0)[1])

        def at_rest() -> bool:
            return not pending and sim.at_rest()

        self._write_goal_steps = write  # type: ignore[method-assign]
        self._wait_s = wait  # type: ignore[method-assign]
        self._at_rest = at_rest  # type: ignore[method-assign]

    def reset_state(self, valve_angle_deg: float = 0.0) -> None:
        """Back to the state after connecting (simulated clock at 0, joints home, valve free)."""
        self.sim.reset(valve_angle_rad=float(np.deg2rad(valve_angle_deg)))
        self._goal_step = np.asarray(self.rig.home_step, dtype=np.int64)

    # --- raw I/O for ServoBackend ----------------------------------------------------------------
    def _write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        self.sim.set_goal_steps(goal_step)

    def _read_joint_steps(self) -> NDArray[np.int64]:
        return self.sim.joint_steps()

    def _set_valve_torque(self, enabled: bool) -> None:
        self.sim.set_torque_enabled(VALVE_INDEX, enabled)

    def _write_valve_goal_deg(self, angle_deg: float) -> None:
        self.sim.set_goal_step(VALVE_INDEX, int(xl330_deg_to_step(angle_deg)))

    def _read_valve_step(self) -> int:
        return self.sim.valve_step()

    def _read_joint_loads(self) -> NDArray[np.int64]:
        """What the XL-320s' Present Load reports: the actuator torque over the stall torque x 1023."""
        stall = self.sim._stall_nm[:N_JOINTS]
        tau = self.sim.torques_nm()[:N_JOINTS]
        return np.clip(np.rint(tau / stall * 1023), -1023, 1023).astype(np.int64)

    def _now_s(self) -> float:
        return self.sim.time_s

    def _wait_s(self, duration_s: float) -> None:
        self.sim.advance(duration_s)

    def _at_rest(self) -> bool:
        return self.sim.at_rest()

    # --- Backend ---------------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:
        """Seeding restarts the twin from its connect state (`reset_state`): the physics has no
        randomness of its own, so this is what makes "same seed, same trajectory" hold on one
        instance too (Gymnasium's reset(seed=...) check). With a randomisation the seed also draws
        the episode's parameters, reading noise and action latency (from the seed alone). `None`
        leaves the state alone."""
        self._seed = seed
        if seed is None:
            return
        if self.randomization:
            self.draw = self.randomization.draw(np.random.default_rng([int(seed), RANDOMIZE_STREAM]), self.params)
            self._build(self.draw.params, self.draw)
        self.reset_state()

    def close(self) -> None:
        self.sim.close()


__all__ = ["SimBackend"]
