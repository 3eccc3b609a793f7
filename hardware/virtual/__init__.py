"""A virtual rig: Protocol 2.0 on a pseudo-terminal, 9 XL-320s and an XL330 over the MuJoCo twin.

    from hardware.virtual import VirtualRig
    with VirtualRig(faults="seed=1,drop=0.001,overload=5@40") as rig:
        env = twin.make_env("90", backend="real", port=rig.port)
"""

from hardware.virtual.faults import FaultSpec
from hardware.virtual.rig import VirtualRig, make_world

__all__ = ["FaultSpec", "VirtualRig", "make_world"]
