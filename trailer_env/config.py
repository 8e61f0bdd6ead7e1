"""Typed, frozen configuration of the TankTrailer environment (units beside every field).

Every config accepts a plain ``dict`` wherever it is passed to the env (so
``gym.make(..., sim={"substeps": 4})`` works) through :func:`coerce`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, TypeVar

import numpy as np

__all__ = ["SimConfig", "ActionLimits", "RewardConfig", "LidarConfig", "ShieldConfig", "coerce", "ACTION_MODES",
           "check_flag", "check_int", "MAX_RAYS"]

#: the two action interfaces (see :mod:`trailer_env.env`)
ACTION_MODES = ("flat", "velocity")

#: [-] most lidar rays per body (each ray is a pymunk query per step)
MAX_RAYS = 1024


def check_flag(name: str, value: Any) -> bool:
    """``value`` as a bool; only True/False (numpy's too): ``"no"`` or 0 are refused, not guessed."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"parameter {name!r} must be True or False, got {type(value).__name__}: {value!r}")
    return bool(value)


def check_int(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi] (not a bool, not a float)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise ValueError(f"parameter {name!r} must be an int in [{lo}, {hi}], got {type(value).__name__}: {value!r}")
    return int(value)


def _positive(owner: str, **values):
    for k, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"{owner}: parameter {k!r} must be a finite number > 0, got {v!r}")


def _nonneg(owner: str, **values):
    for k, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{owner}: parameter {k!r} must be a finite number >= 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Integration of eq. (2) under the flattened feedback (4).

    The agent acts every ``control_period``; the flat input a is held over the
    period (zero-order hold) and the closed loop is integrated with
    ``substeps`` classical RK4 steps of ``control_period / substeps``.
    Against a 32-substep reference, 300 random actions (30 s) end within
    9e-5 m (velocity mode) and 8e-6 m (flat mode) with one substep, 4e-6 m
    and 4e-7 m with two.
    """

    control_period: float = 0.1   # [s] agent period (render_fps = 1 / control_period)
    substeps: int = 1             # [-] RK4 steps per control period
    min_speed: float = 1e-3       # [m/s] |x5| below which the feedback (4) is singular (det A = −x5/ℓ)
    stall_accel: float = 1.0      # [m/s²] tank acceleration applied while singular (restarts forward)

    def __post_init__(self):
        _positive("SimConfig", control_period=self.control_period, min_speed=self.min_speed,
                  stall_accel=self.stall_accel)
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"SimConfig: parameter 'substeps' must be an int >= 1, got {self.substeps!r}")

    @property
    def dt(self) -> float:
        """RK4 step [s]."""
        return self.control_period / self.substeps

    @property
    def render_fps(self) -> int:
        return max(1, int(round(1.0 / self.control_period)))


@dataclasses.dataclass(frozen=True)
class ActionLimits:
    """Scaling of the normalized action a ∈ [-1, 1]² and the speed envelope.

    ``velocity`` mode: a0 -> commanded trailer speed in [min_speed, max_speed],
    a1 -> heading offset of the commanded trailer velocity in
    ±max_heading_offset_deg from the current trailer heading x4.

    ``flat`` mode: a0 -> a1 = d²z3/dt² in ±max_jerk, a1 -> a2 = dz6/dt in
    ±max_turn_accel, then clipped by the envelope that keeps the trailer speed
    z3 in [min_speed, max_speed], |z4| <= max_accel and |z6| <= max_turn_rate.
    """

    min_speed: float = 0.5             # [m/s]  trailer speed floor (keeps x5 >= z3 away from 0)
    max_speed: float = 3.0             # [m/s]  trailer speed ceiling
    max_heading_offset_deg: float = 45.0   # [deg] velocity mode steering range
    tracking_k1: float = 2.0           # [1/s]  ë + k1 ė + k0 e = 0 (paper: 2)
    tracking_k0: float = 1.0           # [1/s²] (paper: 1)
    max_jerk: float = 2.0              # [m/s³] flat a1 scale
    max_turn_accel: float = 1.0        # [rad/s²] flat a2 scale
    max_accel: float = 1.5             # [m/s²] flat envelope on z4 = trailer acceleration
    max_turn_rate: float = 1.0         # [rad/s] flat envelope on z6 = trailer turn rate
    envelope_gain: float = 2.0         # [1/s] how fast the envelope pulls z4, z6 back

    def __post_init__(self):
        _positive("ActionLimits", min_speed=self.min_speed, max_speed=self.max_speed,
                  max_heading_offset_deg=self.max_heading_offset_deg, tracking_k1=self.tracking_k1,
                  tracking_k0=self.tracking_k0, max_jerk=self.max_jerk, max_turn_accel=self.max_turn_accel,
                  max_accel=self.max_accel, max_turn_rate=self.max_turn_rate, envelope_gain=self.envelope_gain)
        if self.min_speed >= self.max_speed:
            raise ValueError(f"ActionLimits: parameter 'min_speed' ({self.min_speed}) must be < "
                             f"'max_speed' ({self.max_speed})")
        if self.max_heading_offset_deg >= 90.0:
            raise ValueError(f"ActionLimits: parameter 'max_heading_offset_deg' must be < 90, "
                             f"got {self.max_heading_offset_deg!r}")

    @property
    def max_heading_offset(self) -> float:
        """[rad]"""
        return math.radians(self.max_heading_offset_deg)


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Weights of the named reward terms (each returned in ``info["rewards"]``)."""

    progress: float = 1.0          # [1/m]  × (d_prev − γ·d_new), trailer-to-goal distance d [m]
    progress_gamma: float = 1.0    # [-]    γ of the potential-based shaping Φ = −d
    success: float = 10.0          # [-]    bonus when the trailer centre enters the goal disc
    collision: float = 10.0        # [-]    penalty on a step with a violation (any cost channel)
    effort: float = 0.01           # [-]    × |a|², a the normalized action

    def __post_init__(self):
        _nonneg("RewardConfig", progress=self.progress, success=self.success, collision=self.collision,
                effort=self.effort)
        g = self.progress_gamma
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not (0.0 < g <= 1.0):
            raise ValueError(f"RewardConfig: parameter 'progress_gamma' must be in (0, 1], got {self.progress_gamma!r}")


@dataclasses.dataclass(frozen=True)
class LidarConfig:
    """Rays cast from the tank centre (around x3) and the trailer centre (around x4)."""

    tank_rays: int = 8          # [-] evenly spaced over 360°, first along the heading
    trailer_rays: int = 8       # [-]
    max_range: float = 15.0     # [m]

    def __post_init__(self):
        for k in ("tank_rays", "trailer_rays"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_RAYS:
                raise ValueError(f"LidarConfig: parameter {k!r} must be an int in [0, {MAX_RAYS}], got {v!r}")
        _positive("LidarConfig", max_range=self.max_range)

    @property
    def n_rays(self) -> int:
        return self.tank_rays + self.trailer_rays


#: ShieldConfig fields removed in certificate format 2 (the end test uses the certificate's error set)
SHIELD_REMOVED_FIELDS = ("tracking_tolerance", "tracking_rate_tolerance", "viable_margin", "viable_margin_gain")


@dataclasses.dataclass(frozen=True)
class ShieldConfig:
    """The follow-set shield (:class:`trailer_env.shield.FollowSetShield`): rollout, margins, reward weights.

    A proposed action is accepted when, after it, the backup (the paper's tracking controller
    following the certificate's backup field, its input applied through the agent's envelope) stays
    clear of every constraint in continuous time (each RK4 substep checked at both ends with margins
    from the substep's motion bound, never below the floors here) and, within ``horizon``, reaches a
    state whose tracking error lies in the certificate's error set with the trailer centre in V
    (:mod:`trailer_env.shield`, design ``docs/design/shield_proof.md`` §1, §4, §5).

    ``tracking_tolerance``, ``tracking_rate_tolerance``, ``viable_margin`` and ``viable_margin_gain``
    are removed (certificate format 2): passing any of them raises ValueError. ``unverified=True`` is
    the explicit opt-out: a certificate for another envelope or control period, or an RK4 substep longer
    than the measured defect bound covers, is then accepted with a WARNING naming each assumption that
    is off, and ``info["shield"]["verified"]`` is False.

    ``proved_only`` (default True) keeps only the backups whose certificate proves the tail after a plan
    (A4, A5, A7 of :mod:`trailer_env.shield`): a shield with no such backup is refused, with each backup's
    reason. ``proved_only=False`` is the explicit opt-in to backups whose tail is checked in the model only
    (the end test ξ ∈ E, y ∈ V, not proved for all time): a WARNING names them and
    ``info["shield"]["verified"]`` is False while one is in use.
    """

    horizon: float = 10.0                   # [s] longest backup rollout (error ~ (1 + t)·e^(−t) at k1=2, k0=1)
    min_horizon: float = 1.0                # [s] shortest backup rollout, even from a converged state
    collision_margin: float = 0.05          # [m] floor of the clearance kept from every obstacle during rollouts
    workspace_margin: float = 0.05          # [m] floor of the clearance kept from the workspace walls
    hitch_margin_deg: float = 1.0           # [deg] floor of the margin below the map's hitch bound
    intervention_penalty: float = 0.1       # [-] reward term ``intervention`` = −this on a step the shield overrides
    follow_set_penalty: float = 0.05        # [-] reward term ``follow_set`` = −this while y is outside the INSIDE paving
    max_start_tries: int = 200              # [-] reset draws until the backup is verified from the start state
    eps: float = 0.1                        # [m] SIVIA precision of the certificate built when none is given
    cell_size: float = 0.5                  # [m] viable-set cell size of that certificate
    unverified: bool = False                # [-] explicit opt-out of the config checks (see the class docstring)
    family: bool = True                     # [-] use the map's whole backup family (followset.family) when no
                                            #     certificate is given; False: member 0 (the map's own field) only
    family_workers: int = 1                 # [-] processes certifying missing family members (1: in this process;
                                            #     more spawns workers: only from a guarded __main__ or a notebook)
    proved_only: bool = True                # [-] use only the members whose certificate proves the tail (then
                                            #     info["shield"]["verified"] is True at every step, unless an
                                            #     assumption is off); refused when no member proves it. False:
                                            #     the explicit opt-in to unproved tails (WARNING, verified False)
    approach_k1: float | None = 5.0         # [1/s] the backup's damping gain while ξ is outside its error set E
    approach_k0: float | None = 6.25        # [1/s²] its stiffness gain there (None, None: the certified gains
                                            #     everywhere); inside E the certified (k1, k0) always apply
    # removed in certificate format 2: refused when given (None = not given)
    tracking_tolerance: None = dataclasses.field(default=None, repr=False, compare=False)
    tracking_rate_tolerance: None = dataclasses.field(default=None, repr=False, compare=False)
    viable_margin: None = dataclasses.field(default=None, repr=False, compare=False)
    viable_margin_gain: None = dataclasses.field(default=None, repr=False, compare=False)

    def __post_init__(self):
        given = [k for k in SHIELD_REMOVED_FIELDS if getattr(self, k) is not None]
        if given:
            raise ValueError(f"ShieldConfig: parameter(s) {given} removed in certificate format 2: the end test "
                             f"uses the certificate's error set (got "
                             + ", ".join(f"{k}={getattr(self, k)!r}" for k in given) + ")")
        _positive("ShieldConfig", horizon=self.horizon, eps=self.eps, cell_size=self.cell_size)
        _nonneg("ShieldConfig", min_horizon=self.min_horizon,
                collision_margin=self.collision_margin, workspace_margin=self.workspace_margin,
                hitch_margin_deg=self.hitch_margin_deg, intervention_penalty=self.intervention_penalty,
                follow_set_penalty=self.follow_set_penalty)
        if self.min_horizon > self.horizon:
            raise ValueError(f"ShieldConfig: parameter 'min_horizon' ({self.min_horizon}) must be <= "
                             f"'horizon' ({self.horizon})")
        if isinstance(self.max_start_tries, bool) or not isinstance(self.max_start_tries, int) \
                or self.max_start_tries < 1:
            raise ValueError(f"ShieldConfig: parameter 'max_start_tries' must be an int >= 1, "
                             f"got {self.max_start_tries!r}")
        check_flag("ShieldConfig.unverified", self.unverified)
        check_flag("ShieldConfig.family", self.family)
        check_flag("ShieldConfig.proved_only", self.proved_only)
        if (self.approach_k1 is None) != (self.approach_k0 is None):
            raise ValueError(f"ShieldConfig: parameters 'approach_k1' and 'approach_k0' are both None (the certified "
                             f"gains everywhere) or both numbers, got approach_k1={self.approach_k1!r}, "
                             f"approach_k0={self.approach_k0!r}")
        if self.approach_k1 is not None:
            for k in ("approach_k1", "approach_k0"):
                v = getattr(self, k)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                    raise ValueError(f"ShieldConfig: parameter {k!r} must be a finite number > 0 (a Hurwitz "
                                     f"error dynamics ë + k1·ė + k0·e = 0) or None, got {v!r}")
        if isinstance(self.family_workers, bool) or not isinstance(self.family_workers, int) \
                or self.family_workers < 1:
            raise ValueError(f"ShieldConfig: parameter 'family_workers' must be an int >= 1, "
                             f"got {self.family_workers!r}")

    @property
    def hitch_margin(self) -> float:
        """[rad]"""
        return math.radians(self.hitch_margin_deg)


T = TypeVar("T")


def coerce(cls: type[T], value: Any, name: str) -> T:
    """``value`` as a ``cls``: None -> defaults, a mapping -> ``cls(**value)``, an instance as is."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = [k for k in value if not (isinstance(k, str) and k in known)]
        if unknown:
            raise ValueError(f"parameter {name!r}: unknown key(s) {sorted(unknown, key=repr)} for {cls.__name__}; "
                             f"known: {sorted(known)}")
        return cls(**value)
    raise ValueError(f"parameter {name!r} must be a {cls.__name__} or a dict, got {type(value).__name__}: {value!r}")
