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
from twin.rig import RigConfig
from twin.sim.physics import VALVE_INDEX, ServoSim
from twin.units import xl330_deg_to_step

log = logging.getLogger(__name__)


class SimBackend(ServoBackend):
    """The MuJoCo twin behind the same interface as the real rig.

    Options: `params`, a parameter overlay (twin.sim.overlay: a TOML path or a mapping in the
    schema of models/gripper_params.toml) for a twin whose build differs from the nominal one;
    unknown options are an error that lists the valid ones. The physics is
    deterministic: the same calls from the same state give the same readings, and `seed()`
    restarts from the connect state.
    """

    OPTIONS: tuple[str, ...] = ("params",)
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
        self.sim = ServoSim(model_path=model_path, rig=self.rig, params=options.get("params"))
        self._seed: int | None = None
        # The hooks ServoBackend polls every 10 ms, bound straight to the simulator: the step loop
        # runs ~150 polls per environment step, so each saved call matters (benchmarks/env_speed.py).
        self._read_joint_steps = self.sim.joint_steps  # type: ignore[method-assign]
        self._now_s = functools.partial(getattr, self.sim.data, "time")  # type: ignore[method-assign]
        self._wait_s = self.sim.advance  # type: ignore[method-assign]
        self._at_rest = self.sim.at_rest  # type: ignore[method-assign]
        self.reset_state()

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
        instance too (Gymnasium's reset(seed=...) check). `None` leaves the state alone."""
        self._seed = seed
        if seed is not None:
            self.reset_state()

    def close(self) -> None:
        self.sim.close()


__all__ = ["SimBackend"]
