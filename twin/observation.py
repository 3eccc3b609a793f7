"""The paper's 19-value observation, with one fixed normalisation for sim and real.

Order (the paper's, Cutler et al., section "State and Action Space"; docs/sources.md):
    [0:9]   the 9 joint angles, servo-ID order            deg / 150        -> [-1, 1]
    [9:17]  X, Y of prong tips 0..3 (x0, y0, x1, y1, ...)  / prong radius   -> [-1, 1]
    [17]    the valve angle                               deg / 180 - 1    -> [-1, 1)
    [18]    the goal angle                                deg / 180 - 1    -> [-1, 1)

The prong tips are computed from the valve angle by trigonometry, as on the rig: prong k points at
valve angle + 90 k degrees. Dividing by the prong radius keeps the observation independent of the
valve's size. No running statistics: the same numbers mean the same thing on every backend.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from twin.rig import N_JOINTS

N_PRONGS = 4
OBS_DIM = N_JOINTS + 2 * N_PRONGS + 2  # = 19
JOINT_ANGLE_SCALE_DEG = 150.0  # XL-320: 300 deg of travel, centred on 0
VALVE_ANGLE_SCALE_DEG = 180.0

JOINTS = slice(0, N_JOINTS)
PRONG_TIPS = slice(N_JOINTS, N_JOINTS + 2 * N_PRONGS)
VALVE_ANGLE = N_JOINTS + 2 * N_PRONGS
GOAL_ANGLE = VALVE_ANGLE + 1

_PRONG_OFFSETS_RAD = np.deg2rad(np.arange(N_PRONGS) * (360.0 / N_PRONGS))


def prong_tips_xy(valve_deg: float) -> NDArray[np.float64]:
    """Unit-radius X, Y of the 4 prong tips, interleaved (x0, y0, x1, y1, ...)."""
    a = np.deg2rad(valve_deg) + _PRONG_OFFSETS_RAD
    return np.stack([np.cos(a), np.sin(a)], axis=-1).reshape(-1)


def build_observation(joints_deg: NDArray[np.float64], valve_deg: float, goal_deg: float) -> NDArray[np.float32]:
    obs = np.empty(OBS_DIM, dtype=np.float32)
    obs[JOINTS] = np.asarray(joints_deg) / JOINT_ANGLE_SCALE_DEG
    obs[PRONG_TIPS] = prong_tips_xy(valve_deg)
    obs[VALVE_ANGLE] = valve_deg / VALVE_ANGLE_SCALE_DEG - 1.0
    obs[GOAL_ANGLE] = goal_deg / VALVE_ANGLE_SCALE_DEG - 1.0
    return obs


def decode_angles_deg(obs: NDArray[np.floating]) -> tuple[float, float]:
    """(valve_deg, goal_deg) back from an observation (handy for analysis and tests)."""
    o = np.asarray(obs, dtype=np.float64)
    return (o[..., VALVE_ANGLE] + 1.0) * VALVE_ANGLE_SCALE_DEG, (o[..., GOAL_ANGLE] + 1.0) * VALVE_ANGLE_SCALE_DEG
