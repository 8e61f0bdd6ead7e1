"""followset: follow sets of a tank towing a trailer, computed rigorously.

Tillet, Jaulin, Le Bars, *Non-linear control under state constraints with
validated trajectories for a mobile robot towing a trailer*. The follow set is
the set of trailer positions y from which, while y follows a desired field Ψ,
the robot's state γ(y) satisfies the state constraints. SIVIA brackets it
between an inner paving (INSIDE boxes: proven safe with outward-rounded
interval arithmetic) and an outer one.

>>> from followset import follow_set, VanDerPol, TankTrailer, HitchAngle
>>> p = follow_set(VanDerPol(scale=1.0), TankTrailer(), [HitchAngle(70)], box=((-4, 4), (-4, 4)), eps=0.1)
"""

__version__ = "0.3.4"

from .constraints import Constraint, HitchAngle, Obstacles, Verdict, Workspace
from .controller import TrackingController
from .fields import Loiter, SympyField, VanDerPol, VectorField
from .flatness import gamma, phi
from .formula import FormulaError, parse_formula
from .maps import internal_problem, paper_problem
from .model import SingularFeedbackError
from .paving import Paving
from .robot import TankTrailer
from .sivia import classify_boxes, follow_set
from .validated import TrajectoryStatus, validate_trajectory
from .viability import ViableSet, viable_set

__all__ = ["follow_set", "classify_boxes", "Paving", "Verdict", "VanDerPol", "Loiter", "SympyField",
           "VectorField", "TankTrailer", "HitchAngle", "Obstacles", "Workspace", "Constraint",
           "TrackingController", "gamma", "phi", "SingularFeedbackError", "paper_problem",
           "internal_problem", "validate_trajectory", "TrajectoryStatus", "viable_set", "ViableSet",
           "FormulaError", "parse_formula", "__version__"]
