"""`DynamixelIO`: the twin's `ServoIO` over the Dynamixel bus, in wall time.

Goals go out in one Sync Write (clamped once more here: nothing outside the rig's limits leaves the
computer), positions come back by Sync Read or one READ per servo (`joint_read`, chosen at connect).
The last step's readings are kept until anything is written (`fresh_joint_step`,
`fresh_valve_step`): a step's end state is read once, not again for the observation.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from hardware.bus import DynamixelBus
from twin.rig import RigConfig
from twin.units import xl320_load_to_signed, xl330_deg_to_step


class DynamixelIO:
    """ServoIO on a `DynamixelBus` (its retries and faults are the bus's)."""

    def __init__(self, bus: DynamixelBus, rig: RigConfig, joint_read: str = "sync") -> None:
        self.bus, self.rig = bus, rig
        self.joint_read = joint_read  # "sync" (Sync Read) or "single" (one READ per servo)
        self._joint_ids = tuple(rig.joint_ids)
        self.fresh_joint_step: NDArray[np.int64] | None = None
        self.fresh_valve_step: int | None = None
        self.fresh_joint_load: NDArray[np.int64] | None = None

    def invalidate(self) -> None:
        """Kept readings are stale from here (a write, a new step, a recovery)."""
        self.fresh_joint_step = None
        self.fresh_valve_step = None
        self.fresh_joint_load = None

    def write_goal_steps(self, goal_step: NDArray[np.int64]) -> None:
        goal = self.rig.clamp_steps(goal_step)
        self.invalidate()
        self.bus.sync_write("goal_position", {sid: int(g) for sid, g in zip(self._joint_ids, goal)})

    def write_moving_speeds_raw(self, speed_raw: NDArray[np.int64]) -> None:
        self.invalidate()
        self.bus.sync_write("moving_speed", {sid: int(v) for sid, v in zip(self._joint_ids, speed_raw)})

    def _read(self, item: str) -> dict[int, int]:
        ids = self._joint_ids
        return self.bus.sync_read(item, ids) if self.joint_read == "sync" else self.bus.read_many(item, ids)

    def read_joint_steps(self) -> NDArray[np.int64]:
        values = self._read("present_position")
        steps = np.array([values[sid] for sid in self._joint_ids], dtype=np.int64)
        self.fresh_joint_step = steps
        return steps

    def read_valve_step(self) -> int:
        return self.bus.read(self.rig.valve_id, "present_position")

    def set_valve_torque(self, enabled: bool) -> None:
        self.invalidate()
        self.bus.write(self.rig.valve_id, "torque_enable", int(bool(enabled)))

    def write_valve_goal_deg(self, angle_deg: float) -> None:
        self.invalidate()
        self.bus.write(self.rig.valve_id, "goal_position", int(xl330_deg_to_step(angle_deg)))

    def read_joint_loads(self) -> NDArray[np.int64]:
        raw = self._read("present_load")
        return xl320_load_to_signed([raw[sid] for sid in self._joint_ids])

    def read_joint_state(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Positions and signed loads of one instant: ONE Sync Read of registers 37..42 (Present
        Position, Speed, Load), or one span READ per servo. Both are kept as fresh readings."""
        keys = ("present_position", "present_speed", "present_load")
        ids = self._joint_ids
        if self.joint_read == "sync":
            values = self.bus.sync_read_span(keys, ids)
        else:
            values = {sid: tuple(self.bus.read(sid, k) for k in keys) for sid in ids}
        steps = np.array([values[sid][0] for sid in ids], dtype=np.int64)
        loads = xl320_load_to_signed([values[sid][2] for sid in ids])
        self.fresh_joint_step, self.fresh_joint_load = steps, loads
        return steps, loads

    def now_s(self) -> float:
        return time.monotonic()

    def wait_s(self, duration_s: float) -> None:
        time.sleep(duration_s)

    def at_rest(self) -> bool:
        return False  # the rig cannot know; the step rule's timeout (or stall rule) ends a step
