"""Fingertip touch sensing (beyond the paper: its future work, "when the gripper touches the valve").

A `TouchReader` gives the three fingertips' normal contact forces in newtons, finger order. The
twin has one: MuJoCo touch sensors on a site around each fingertip (models/gripper.xml,
`finger<k>_touch`), which sum the normal forces of the contacts inside it. The virtual rig serves
the same reader from its twin (hardware.virtual). The real rig has no fingertip sensors yet: its
backend takes a reader handed in (`touch_reader=`) and refuses `observe=("touch",)` without one;
a reader for real sensors (the lab's later rig read pressure sensors over an Arduino, docs/rig.md)
is the next step.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from twin.rig import N_FINGERS

TOUCH_SENSOR_NAMES = tuple(f"finger{k + 1}_touch" for k in range(N_FINGERS))
# A fingertip counts as touching above this force (the contact reward, --reward-contact).
TOUCH_CONTACT_N = 0.02


class TouchReader(Protocol):
    def read_touch_n(self) -> NDArray[np.float64]:
        """The 3 fingertips' normal contact forces (N), finger order."""


def contact_fraction(touch_n: NDArray[np.floating]) -> float:
    """The fraction of fingertips touching (0, 1/3, 2/3 or 1)."""
    return float(np.count_nonzero(np.asarray(touch_n) > TOUCH_CONTACT_N)) / N_FINGERS
