"""Robot geometry: the tank, the trailer and the hitch as oriented rectangles.

Pure float geometry (no interval code here), used by the simulator, the
independent soundness checks and the figures. The interval version of the same
shapes lives in :mod:`followset.constraints`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["TankTrailer", "rectangle_corners"]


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
    def from_dict(cls, d) -> "TankTrailer":
        unknown = set(d) - {"hitch", "tank", "trailer"}
        if unknown:
            raise ValueError(f"robot: unknown key(s) {sorted(unknown)}; known: hitch, tank, trailer")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def rectangle_corners(center, heading, length: float, width: float) -> np.ndarray:
    """Corners (..., 4, 2), counter-clockwise, of rectangles centred on ``center`` along ``heading``."""
    center = np.asarray(center, dtype=float)
    heading = np.asarray(heading, dtype=float)
    d = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    n = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    hl, hw = 0.5 * length, 0.5 * width
    signs = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float)
    return (center[..., None, :] + signs[:, 0, None] * hl * d[..., None, :]
            + signs[:, 1, None] * hw * n[..., None, :])
