"""The observation vector (pure numpy, batched) and its documented Box.

The table of entries (index, name, meaning, unit, bounds) is in the ``TankTrailerEnv``
docstring (``trailer_env/env.py``) and, for a given lidar configuration, returned by
:func:`observation_table` (rows built from ``OBS_STATE``).

D is the workspace diagonal. Values are clipped into the bounds (dtype float32).
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from followset import model

from .config import LidarConfig
from .kernels import observe_kernel

__all__ = ["OBS_STATE", "observation_space", "observe", "observation_table"]

_RATE = 10.0   # [m/s], [m/s²], [rad/s] clip of the rate entries

#: (name, meaning, unit) of the non-lidar entries, in order
OBS_STATE = (
    ("trailer_speed", "z3 = x5 cos(x3 − x4), trailer centre speed", "m/s"),
    ("trailer_accel", "z4 = v1, trailer acceleration (controller state)", "m/s²"),
    ("trailer_turn_rate", "z6 = ẋ4 = (x5/ℓ) sin(x3 − x4)", "rad/s"),
    ("tank_speed", "x5", "m/s"),
    ("hitch_angle", "x3 − x4 wrapped to [−π, π)", "rad"),
    ("goal_forward", "goal centre − trailer centre along x4", "m"),
    ("goal_left", "goal centre − trailer centre, left of x4", "m"),
)


def _bounds(diameter: float, lidar: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    lo = [-_RATE, -_RATE, -_RATE, -_RATE, -math.pi, -diameter, -diameter] + [0.0] * lidar.n_rays
    hi = [_RATE, _RATE, _RATE, _RATE, math.pi, diameter, diameter] + [lidar.max_range] * lidar.n_rays
    return np.array(lo, dtype=np.float32), np.array(hi, dtype=np.float32)


def observation_space(diameter: float, lidar: LidarConfig) -> spaces.Box:
    lo, hi = _bounds(diameter, lidar)
    return spaces.Box(lo, hi, dtype=np.float32)


def observation_table(diameter: float, lidar: LidarConfig) -> list[tuple[int, str, str, str, float, float]]:
    """(index, name, meaning, unit, low, high) for every entry."""
    lo, hi = _bounds(diameter, lidar)
    rows = [(i, n, m, u) for i, (n, m, u) in enumerate(OBS_STATE)]
    i = len(rows)
    for k in range(lidar.tank_rays):
        rows.append((i, f"lidar_tank_{k}", f"range along x3 + {360 * k / lidar.tank_rays:g}° from the tank centre", "m"))
        i += 1
    for k in range(lidar.trailer_rays):
        rows.append((i, f"lidar_trailer_{k}", f"range along x4 + {360 * k / lidar.trailer_rays:g}° from the trailer centre", "m"))
        i += 1
    return [(i, n, m, u, float(lo[i]), float(hi[i])) for i, n, m, u in rows]


def observe(s: np.ndarray, goal: np.ndarray, ranges: np.ndarray, hitch: float,
            low: np.ndarray, high: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
    """Observations (N, 7 + R) float32 from states s (N, 6), goal centres (N, 2), lidar (N, R).

    ``z`` (N, 6): the flat state φ(s), eq. (5), if already computed.
    """
    s = np.ascontiguousarray(s, dtype=float)
    if z is None:
        z = model.flat_from_state(s[:, :5], s[:, 5], hitch)       # eq. (5)
    out = np.empty((s.shape[0], len(OBS_STATE) + np.shape(ranges)[1]), dtype=np.float32)
    observe_kernel(s, np.ascontiguousarray(z, dtype=float), np.ascontiguousarray(goal, dtype=float),
                   np.ascontiguousarray(ranges, dtype=float), low, high, out)     # kernels.obs_row per robot
    return out
