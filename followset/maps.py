"""Built-in problem definitions shared by followset and trailer_env.

``paper`` is the external-collision case of the paper's Fig. 11: workspace
[-30, 30]², one polygonal obstacle, Van der Pol field with scale 0.1, ℓ = 1.
"""

from __future__ import annotations

from .constraints import HitchAngle, Obstacles, Workspace
from .fields import VanDerPol
from .robot import TankTrailer

__all__ = ["PAPER_OBSTACLE", "PAPER_WORKSPACE", "paper_problem", "internal_problem"]

#: the purple polygon of Fig. 11 [m]
PAPER_OBSTACLE = ((7.0, -3.0), (13.0, -6.0), (14.0, 2.0), (10.0, 6.0), (6.0, 2.0))
PAPER_WORKSPACE = ((-30.0, 30.0), (-30.0, 30.0))


def paper_problem(hitch_bound: bool = False) -> dict:
    """Keyword arguments of :func:`followset.follow_set` for the ``paper`` map (Fig. 11).

    ``hitch_bound=True`` adds the 70° internal-collision bound (all the map's constraints).
    """
    constraints = [Obstacles([PAPER_OBSTACLE]), Workspace(PAPER_WORKSPACE)]
    if hitch_bound:
        constraints.append(HitchAngle(70.0))
    return {"field": VanDerPol(mu=1.0, scale=0.1), "robot": TankTrailer(),
            "constraints": constraints, "box": PAPER_WORKSPACE}


def internal_problem(scale: float = 1.0, half_width: float = 4.0) -> dict:
    """The internal-collision case (Fig. 12): hitch bound 70°, no obstacle."""
    return {"field": VanDerPol(mu=1.0, scale=scale), "robot": TankTrailer(),
            "constraints": [HitchAngle(70.0)],
            "box": ((-half_width, half_width), (-half_width, half_width))}
