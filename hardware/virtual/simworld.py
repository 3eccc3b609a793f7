"""The MuJoCo twin behind the virtual rig: `twin.sim.physics.ServoSim` as a `ServoWorld`.

ServoSim already speaks the servos' raw units (goal steps, torque enable, XL-320 torque limit and
moving speed, quantised present positions, the XL330's 0..4095 encoder); this adapter only fixes
the start state and checks the protocol. At power-up every servo is unpowered: the emulated
firmware's boot (hardware.virtual.servo) turns torque off and loads the registers' initial
values, so the real backend has to configure them exactly as on the rig.
"""

from __future__ import annotations

import math
from typing import Any

from hardware.virtual.world import ServoWorld
from twin.rig import RigConfig


def ServoSimWorld(rig: RigConfig | None = None, valve_start_deg: float = 0.0, params: Any = None) -> ServoWorld:  # noqa: N802
    """A fresh ServoSim (joints at home, valve at `valve_start_deg`) checked against ServoWorld.

    `params`: a parameter overlay (twin.sim.overlay), so that the virtual rig stands in for a rig
    whose build differs from the nominal twin."""
    from twin.sim.physics import ServoSim

    sim = ServoSim(rig=rig, params=params)
    sim.reset(valve_angle_rad=math.radians(valve_start_deg))
    if not isinstance(sim, ServoWorld):
        missing = [n for n in ServoWorld.__protocol_attrs__ if not hasattr(sim, n)]  # type: ignore[attr-defined]
        raise TypeError(f"twin.sim.physics.ServoSim no longer provides {missing} of the ServoWorld protocol")
    return sim
