"""Robot geometry: the tank, the trailer and the hitch as oriented rectangles.

Pure float geometry (no interval code here), used by the simulator, the
independent soundness checks and the figures. The interval version of the same
shapes lives in :mod:`followset.constraints`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import numba
import numpy as np

from . import jsoncheck

__all__ = ["TankTrailer", "rectangle_corners", "MAX_ROBOT_SIZE"]

#: [m] largest hitch length, tank or trailer size accepted from a file (a bound, not a design limit)
MAX_ROBOT_SIZE = 1000.0


@dataclasses.dataclass(frozen=True)
class TankTrailer:
    """Geometry of the tank-trailer robot (defaults: the paper's robot, ℓ = 1).

    The tank is a ``tank = (length, width)`` rectangle centred on (x1, x2) along
    the heading x3; the trailer a ``trailer = (length, width)`` rectangle centred
    on y along x4; the hitch is the segment between the two centres.
    """

    hitch: float = 1.0                        # [m] distance tank centre - trailer centre (ℓ)
    tank: tuple[float, float] = (1.0, 0.6)     # [m] (length, width)
    trailer: tuple[float, float] = (0.6, 0.4)  # [m] (length, width)

    def __post_init__(self):
        object.__setattr__(self, "tank", tuple(float(v) for v in self.tank))
        object.__setattr__(self, "trailer", tuple(float(v) for v in self.trailer))
        if not (math.isfinite(self.hitch) and self.hitch > 0):
            raise ValueError(f"TankTrailer: parameter 'hitch' must be a finite length > 0, got {self.hitch!r}")
        for name in ("tank", "trailer"):
            v = getattr(self, name)
            if len(v) != 2 or not all(math.isfinite(c) and c > 0 for c in v):
                raise ValueError(f"TankTrailer: parameter {name!r} must be (length, width) > 0, got {v!r}")

    @property
    def bounding_radius(self) -> float:
        """Radius around the trailer centre that holds the whole robot [m]."""
        tl, tw = self.tank
        rl, rw = self.trailer
        return max(self.hitch + math.hypot(tl / 2, tw / 2), math.hypot(rl / 2, rw / 2))

    def parts(self, x) -> dict[str, np.ndarray]:
        """Corners of each part for states x (..., 5): name -> (..., 4, 2); hitch -> (..., 2, 2)."""
        x = np.asarray(x, dtype=float)
        tank_c = x[..., 0:2]
        y = tank_c - self.hitch * np.stack([np.cos(x[..., 3]), np.sin(x[..., 3])], axis=-1)
        return {
            "tank": rectangle_corners(tank_c, x[..., 2], *self.tank),
            "trailer": rectangle_corners(y, x[..., 3], *self.trailer),
            "hitch": np.stack([y, tank_c], axis=-2),
        }

    def to_dict(self) -> dict:
        return {"hitch": self.hitch, "tank": list(self.tank), "trailer": list(self.trailer)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], name: str = "robot") -> "TankTrailer":
        """Inverse of :meth:`to_dict` for untrusted input (a map file, a certificate manifest).

        Missing keys take the defaults. Errors are ``ValueError`` naming ``name``, the
        parameter and the bad value: numbers must be reals (not bools or strings),
        lengths in (0, :data:`MAX_ROBOT_SIZE`] m.
        """
        d = jsoncheck.check_keys(d, name, ("hitch", "tank", "trailer"))
        kw: dict[str, Any] = {}
        if "hitch" in d:
            kw["hitch"] = jsoncheck.number(d["hitch"], f"{name}: parameter 'hitch'", lo=0.0, lo_open=True,
                                           hi=MAX_ROBOT_SIZE, unit="m")
        for part in ("tank", "trailer"):
            if part in d:
                v = jsoncheck.numbers_array(d[part], (2,), f"{name}: parameter {part!r} (length, width)",
                                            bound=MAX_ROBOT_SIZE)
                if not np.all(v > 0):
                    raise ValueError(f"{name}: parameter {part!r} must be (length, width) > 0 m, got {v.tolist()}")
                kw[part] = (float(v[0]), float(v[1]))
        return cls(**kw)


# _nrt=False: takes arrays but allocates none, so a call does no reference counting
# (~100 ns per call saved in the shield's rollouts, which call these millions of times).
@numba.njit(cache=True, nogil=True, _nrt=False)
def corners_row(cx, cy, heading, length, width, out, j):
    """out[j:j+4] = corners (counter-clockwise) of one rectangle centred on (cx, cy) along ``heading``.

    The one implementation of the box corners (:func:`rectangle_corners` and the
    compiled collision / workspace checks of ``trailer_env.geometry`` call it).
    """
    d0 = math.cos(heading)
    d1 = math.sin(heading)
    n0, n1 = -d1, d0
    hl, hw = 0.5 * length, 0.5 * width
    for k in range(4):
        s0 = 1.0 if k < 2 else -1.0                       # signs (1,-1), (1,1), (-1,1), (-1,-1)
        s1 = 1.0 if (k == 1 or k == 2) else -1.0
        out[j + k, 0] = cx + s0 * hl * d0 + s1 * hw * n0
        out[j + k, 1] = cy + s0 * hl * d1 + s1 * hw * n1


@numba.njit("void(float64[:, ::1], float64[::1], float64, float64, float64[:, :, ::1])", cache=True, nogil=True)
def _corners_kernel(center, heading, length, width, out):
    for i in range(center.shape[0]):
        corners_row(center[i, 0], center[i, 1], heading[i], length, width, out[i], 0)


def rectangle_corners(center, heading, length: float, width: float) -> np.ndarray:
    """Corners (..., 4, 2), counter-clockwise, of rectangles centred on ``center`` along ``heading``."""
    center = np.asarray(center, dtype=float)
    heading = np.asarray(heading, dtype=float)
    lead = np.broadcast_shapes(center.shape[:-1], heading.shape)
    c = np.ascontiguousarray(np.broadcast_to(center, lead + (2,)).reshape(-1, 2)).copy()
    h = np.ascontiguousarray(np.broadcast_to(heading, lead).reshape(-1)).copy()
    out = np.empty((c.shape[0], 4, 2))
    _corners_kernel(c, h, float(length), float(width), out)
    return out.reshape(lead + (4, 2))
