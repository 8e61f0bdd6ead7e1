"""The agent's actuator envelope, how the backup drives, and the steady backup's flat inputs.

Design: ``docs/design/shield_proof.md`` §2 (issue #12). Notation of :mod:`followset.controller`: flat state
z = (y1, y2, z3, z4, z5, z6) (z3 trailer speed [m/s], z4 its rate [m/s²], z5 heading, z6 turn rate [rad/s]),
flat inputs a1 = ż4 [m/s³], a2 = ż6 [rad/s²].

* :class:`Envelope`: the flat-mode actuator envelope of ``trailer_env.config.ActionLimits`` (same fields,
  defaults and units; followset may not import trailer_env, so the defaults are copied here and
  ``tests/test_actuator_envelope.py`` keeps them equal).
* :class:`Backup`: the backup's constant speed v (or "auto"), the reserve ρ held back for the error feedback,
  the radius r of the tracking-error set E and the control period h the tail is proved for.
* :func:`steady_inputs`: z3, z4, z6, a1, a2, κ, dκ/ds of the steady backup (tracking error 0) in floats, the
  formulas of design §2.1; the float reference of the tests and of the refusal messages.
* :func:`row_margins`: the rows of "the steady inputs fit the envelope minus ρ" (design §2.2), as float margins
  (≥ 0: the row holds), with the same names as :class:`followset.constraints.ActuatorEnvelope`'s rows.
* :func:`pick_speed` / :func:`check_speed`: the float pre-check of a speed v on the limit cycle ("How certify
  picks v", design §2.3); :class:`EnvelopeError` names the failing bound, where, the value and a speed that fits.

Everything here is float (not a proof): the proof is ``ActuatorEnvelope`` on boxes, in interval arithmetic.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, Mapping

import numpy as np

from .jsoncheck import MAX_COORD

__all__ = ["Envelope", "Backup", "EnvelopeError", "steady_inputs", "row_margins", "ROW_INFO", "pick_speed",
           "check_speed", "speed_grid", "SPEED_STEP"]

log = logging.getLogger(__name__)

#: [m/s] grid of the backup speeds :func:`pick_speed` tries
SPEED_STEP = 0.05


class EnvelopeError(ValueError):
    """The backup cannot fit the actuator envelope; the message names the bound, where, the value and a speed
    that would fit (if any)."""


def _brief(v: Any, n: int = 80) -> str:
    r = repr(v)
    return r if len(r) <= n else r[:n] + "..."


def _positive(owner: str, name: str, v: Any) -> float:
    """``v`` as a float in (0, MAX_COORD]; bools, text, NaN and numbers beyond the map format's bound on every
    number (:data:`~followset.jsoncheck.MAX_COORD`) refused, naming the parameter and the value."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{owner}: parameter {name!r} must be a number, got {_brief(v)}")
    f = float(v)
    if not (math.isfinite(f) and 0 < f <= MAX_COORD):
        raise ValueError(f"{owner}: parameter {name!r} must be a finite number in (0, {MAX_COORD:g}], "
                         f"got {_brief(v)}")
    return f


def _strict_dict(cls, d: Mapping, owner: str) -> dict:
    if not isinstance(d, Mapping):
        raise ValueError(f"{owner}: expected an object, got {type(d).__name__}: {_brief(d)}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in d if k not in names]
    if unknown:
        raise ValueError(f"{owner}: unknown key(s) {sorted(map(_brief, unknown))}; known: {names}")
    return dict(d)


@dataclasses.dataclass(frozen=True)
class Envelope:
    """The agent's flat-mode actuator envelope (``trailer_env.config.ActionLimits``, same defaults and units;
    the tests keep them equal).

    The agent's input set at z is A(z) = {envelope_row(z, (c0·J, c1·T)) : c ∈ [−1, 1]²}: |a1| ≤ J, |a2| ≤ T,
    then clipped so that −ω ≤ z6 + a2/g ≤ ω and acc_lo(z3) ≤ z4 + a1/g ≤ acc_hi(z3) with
    acc_hi(z3) = min(A, (g/2)(v_max − z3)), acc_lo(z3) = max(−A, (g/2)(v_min − z3)) (design §2.2).
    Every field: a finite number > 0; min_speed < max_speed.
    """

    min_speed: float = 0.5        # [m/s]    v_min, trailer speed floor
    max_speed: float = 3.0        # [m/s]    v_max, trailer speed ceiling
    max_accel: float = 1.5        # [m/s²]   A, bound on z4
    max_turn_rate: float = 1.0    # [rad/s]  ω, bound on z6
    max_jerk: float = 2.0         # [m/s³]   J, bound on a1
    max_turn_accel: float = 1.0   # [rad/s²] T, bound on a2
    envelope_gain: float = 2.0    # [1/s]    g, how fast the envelope pulls z4, z6 back
    tracking_k1: float = 2.0      # [1/s]    ë + k1·ė + k0·e = 0 (the backup's tracking gains)
    tracking_k0: float = 1.0      # [1/s²]

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _positive("Envelope", f.name, getattr(self, f.name)))
        if self.min_speed >= self.max_speed:
            raise ValueError(f"Envelope: parameter 'min_speed' ({self.min_speed}) must be < 'max_speed' "
                             f"({self.max_speed})")

    def to_dict(self) -> dict:
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Envelope":
        """Strict inverse of :meth:`to_dict`: unknown keys refused, missing keys take the defaults."""
        return cls(**_strict_dict(cls, d, "envelope"))

    def acc_hi(self, z3):
        """[m/s²] upper bound on z4 + a1/g at speed z3 (floats)."""
        return np.minimum(self.max_accel, 0.5 * self.envelope_gain * (self.max_speed - np.asarray(z3, float)))

    def acc_lo(self, z3):
        """[m/s²] lower bound on z4 + a1/g at speed z3 (floats)."""
        return np.maximum(-self.max_accel, 0.5 * self.envelope_gain * (self.min_speed - np.asarray(z3, float)))


@dataclasses.dataclass(frozen=True)
class Backup:
    """How the backup drives.

    ``speed``: [m/s] the constant trailer speed v of the backup Ψ_v (finite > 0), or "auto" (certify picks the
    largest v on a 0.05 m/s grid that fits, :func:`pick_speed`); ``reserve`` ρ [-] in [0, 1): the share of each
    envelope bound held back for the error feedback; ``error_radius`` r [m/s], finite > 0: the |e| radius of the
    tracking-error set E the certificate proves; ``control_period`` h [s], finite > 0: the env's period the tail
    is proved for; ``prove_tail`` (bool): try the tail proof (A4, A5, A7; then V is the robust viable set, smaller
    than the exact flow's), or not (false: V is the exact flow's viable set and the tail is reported unproved, the
    permissive twin of a member whose tail is proved).
    """

    speed: float | str = "auto"   # [m/s] or "auto"
    reserve: float = 0.25         # [-]
    error_radius: float = 0.1     # [m/s]
    control_period: float = 0.1   # [s]
    prove_tail: bool = True       # [-]

    def __post_init__(self):
        if isinstance(self.speed, str):
            if self.speed != "auto":
                raise ValueError(f"Backup: parameter 'speed' must be a number > 0 [m/s] or \"auto\", "
                                 f"got {_brief(self.speed)}")
        else:
            object.__setattr__(self, "speed", _positive("Backup", "speed", self.speed))
        r = self.reserve
        if isinstance(r, (bool, np.bool_)) or not isinstance(r, (int, float, np.integer, np.floating)) \
                or not (0.0 <= float(r) < 1.0):     # NaN fails the comparison
            raise ValueError(f"Backup: parameter 'reserve' must be a number in [0, 1), got {_brief(r)}")
        object.__setattr__(self, "reserve", float(r))
        object.__setattr__(self, "error_radius", _positive("Backup", "error_radius", self.error_radius))
        object.__setattr__(self, "control_period", _positive("Backup", "control_period", self.control_period))
        if not isinstance(self.prove_tail, (bool, np.bool_)):
            raise ValueError(f"Backup: parameter 'prove_tail' must be true or false, got {_brief(self.prove_tail)}")
        object.__setattr__(self, "prove_tail", bool(self.prove_tail))

    def to_dict(self) -> dict:
        """JSON-safe dict; ``prove_tail`` only when false (the default leaves the maps' content hashes as they were)."""
        d = {"speed": self.speed if isinstance(self.speed, str) else float(self.speed),
             "reserve": float(self.reserve), "error_radius": float(self.error_radius),
             "control_period": float(self.control_period)}
        if not self.prove_tail:
            d["prove_tail"] = False
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "Backup":
        """Strict inverse of :meth:`to_dict`: unknown keys refused, missing keys take the defaults."""
        return cls(**_strict_dict(cls, d, "backup"))


# ------------------------------------------------------------------------------------------ steady inputs
def steady_inputs(field, y, speed: float | None = None) -> dict[str, np.ndarray]:
    """Flat state and inputs of the steady backup (tracking error 0) at y, in floats (design §2.1).

    ``field``: a :class:`~followset.fields.VectorField` Ψ; ``y``: points (..., 2) [m] (one point (2,) allowed);
    ``speed``: None for ẏ = Ψ, or v > 0 [m/s] for Ψ_v = v·Ψ/|Ψ| (same streamlines). Returns arrays of shape
    ``y.shape[:-1]``: z3 [m/s], z4 [m/s²], z6 [rad/s], a1 [m/s³], a2 [rad/s²], kappa [1/m], dkds [1/m²].
    With n² = |Ψ|², p_k = Ψ·L^kΨ, d_k = det(Ψ, L^kΨ) (L²Ψ = ``field.lie2``, L³Ψ = ``field.lie3``):
    z3 = n, z4 = p2/n, z6 = d2/n², a1 = p3/n + d2²/n³, a2 = d3/n² − 2·p2·d2/n⁴, κ = d2/n³,
    dκ/ds = d3/n⁴ − 3·d2·p2/n⁶; for Ψ_v: z3 = v, z4 = a1 = 0, z6 = v·κ, a2 = v²·dκ/ds.
    Where Ψ = 0 the values are inf/NaN (no warning).
    """
    y = np.asarray(y, dtype=float)
    if y.shape[-1:] != (2,):
        raise ValueError(f"steady_inputs: parameter 'y' must have shape (..., 2), got {y.shape}")
    if speed is not None:
        speed = _positive("steady_inputs", "speed", speed)
    P, L2, L3 = field(y), field.lie2(y), field.lie3(y)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        n2 = P[..., 0] ** 2 + P[..., 1] ** 2
        n = np.sqrt(n2)
        p2 = P[..., 0] * L2[..., 0] + P[..., 1] * L2[..., 1]
        d2 = P[..., 0] * L2[..., 1] - P[..., 1] * L2[..., 0]
        p3 = P[..., 0] * L3[..., 0] + P[..., 1] * L3[..., 1]
        d3 = P[..., 0] * L3[..., 1] - P[..., 1] * L3[..., 0]
        kappa = d2 / (n2 * n)
        dkds = d3 / n2**2 - 3 * d2 * p2 / n2**3
        if speed is None:
            return {"z3": n, "z4": p2 / n, "z6": d2 / n2, "a1": p3 / n + d2**2 / (n2 * n),
                    "a2": d3 / n2 - 2 * p2 * d2 / n2**2, "kappa": kappa, "dkds": dkds}
        zero = np.zeros_like(n)
        return {"z3": np.full_like(n, speed), "z4": zero, "z6": speed * kappa, "a1": zero.copy(),
                "a2": speed * speed * dkds, "kappa": kappa, "dkds": dkds}


#: row name -> (what it bounds, unit, which envelope bound); the rows of design §2.2 with the reserve ρ and the
#: error radius ε (every bound b shrunk to (1 − ρ)·b; the speed band leaves ε on each side)
ROW_INFO = {
    "speed_lo": ("z3 - (v_min + eps)", "m/s", "min_speed"),
    "speed_hi": ("z3 - ((1-rho) v_max - eps)", "m/s", "max_speed"),
    "accel": ("|z4| - (1-rho) A", "m/s^2", "max_accel"),
    "turn_rate": ("|z6| - (1-rho) omega", "rad/s", "max_turn_rate"),
    "jerk": ("|a1| - (1-rho) J", "m/s^3", "max_jerk"),
    "turn_accel": ("|a2| - (1-rho) T", "rad/s^2", "max_turn_accel"),
    "turn_coupled": ("|z6 + a2/g| - (1-rho) omega", "rad/s", "max_turn_rate"),
    "accel_coupled_hi": ("z4 + a1/g - (1-rho) acc_hi(z3 + eps)", "m/s^2", "max_speed"),
    "accel_coupled_lo": ("(1-rho) acc_lo(z3 - eps) - (z4 + a1/g)", "m/s^2", "min_speed"),
}

#: the rows that can fail at constant speed v (z4 = a1 = 0 there, so "accel" and "jerk" hold)
CONSTANT_SPEED_ROWS = ("speed_lo", "speed_hi", "turn_rate", "turn_accel", "turn_coupled", "accel_coupled_hi",
                       "accel_coupled_lo")


def _check_reserve(owner: str, reserve, error_radius) -> tuple[float, float]:
    if isinstance(reserve, (bool, np.bool_)) or not isinstance(reserve, (int, float, np.integer, np.floating)) \
            or not (0.0 <= float(reserve) < 1.0):
        raise ValueError(f"{owner}: parameter 'reserve' must be a number in [0, 1), got {_brief(reserve)}")
    if isinstance(error_radius, (bool, np.bool_)) or not isinstance(error_radius, (int, float, np.integer,
                                                                                   np.floating)) \
            or not (math.isfinite(float(error_radius)) and float(error_radius) >= 0.0):
        raise ValueError(f"{owner}: parameter 'error_radius' must be a finite number >= 0 [m/s], "
                         f"got {_brief(error_radius)}")
    return float(reserve), float(error_radius)


def row_margins(q: Mapping[str, np.ndarray], envelope: Envelope, reserve: float = 0.25,
                error_radius: float = 0.0) -> dict[str, np.ndarray]:
    """Float value of each row of :data:`ROW_INFO` at the steady inputs ``q`` (:func:`steady_inputs`): the row
    holds where the value is ≤ 0 (the amount by which the input exceeds its bound minus the reserve).

    ``envelope``: :class:`Envelope`; ``reserve`` ρ in [0, 1); ``error_radius`` ε ≥ 0 [m/s] (the speed band).
    """
    rho, eps = _check_reserve("row_margins", reserve, error_radius)
    e, k = envelope, 1.0 - rho
    z3, z4, z6, a1, a2 = (np.asarray(q[n], float) for n in ("z3", "z4", "z6", "a1", "a2"))
    g = e.envelope_gain
    with np.errstate(invalid="ignore"):
        qa = z4 + a1 / g
        return {"speed_lo": (e.min_speed + eps) - z3,
                "speed_hi": z3 - (k * e.max_speed - eps),
                "accel": np.abs(z4) - k * e.max_accel,
                "turn_rate": np.abs(z6) - k * e.max_turn_rate,
                "jerk": np.abs(a1) - k * e.max_jerk,
                "turn_accel": np.abs(a2) - k * e.max_turn_accel,
                "turn_coupled": np.abs(z6 + a2 / g) - k * e.max_turn_rate,
                "accel_coupled_hi": qa - k * e.acc_hi(z3 + eps),
                "accel_coupled_lo": k * e.acc_lo(z3 - eps) - qa}


def _bound_text(row: str, envelope: Envelope, reserve: float, error_radius: float) -> str:
    e, k = envelope, 1.0 - reserve
    return {"speed_lo": f"{e.min_speed + error_radius:.4g} (min_speed + error_radius)",
            "speed_hi": f"{k * e.max_speed - error_radius:.4g} (max_speed·(1−reserve) − error_radius)",
            "accel": f"{k * e.max_accel:.4g} (max_accel·(1−reserve))",
            "turn_rate": f"{k * e.max_turn_rate:.4g} (max_turn_rate·(1−reserve))",
            "jerk": f"{k * e.max_jerk:.4g} (max_jerk·(1−reserve))",
            "turn_accel": f"{k * e.max_turn_accel:.4g} (max_turn_accel·(1−reserve))",
            "turn_coupled": f"{k * e.max_turn_rate:.4g} (max_turn_rate·(1−reserve))",
            "accel_coupled_hi": "(1−reserve)·acc_hi(z3 + error_radius)",
            "accel_coupled_lo": "(1−reserve)·acc_lo(z3 − error_radius)"}[row]


_ROW_VALUE = {"speed_lo": ("z3", "z3"), "speed_hi": ("z3", "z3"), "accel": ("|z4|", "z4"),
              "turn_rate": ("|z6|", "z6"), "jerk": ("|a1|", "a1"), "turn_accel": ("|a2|", "a2"),
              "turn_coupled": ("|z6 + a2/g|", None), "accel_coupled_hi": ("z4 + a1/g", None),
              "accel_coupled_lo": ("z4 + a1/g", None)}


def speed_grid(envelope: Envelope) -> np.ndarray:
    """[m/s] the candidate backup speeds: multiples of :data:`SPEED_STEP` in (0, max_speed]."""
    n = int(math.floor(envelope.max_speed / SPEED_STEP + 1e-9))
    return np.round(np.arange(1, n + 1) * SPEED_STEP, 10)


def _fit_table(field, pts: np.ndarray, envelope: Envelope, reserve: float, error_radius: float):
    """Worst row value over the points for every grid speed: (grid (S,), worst (S,), rows {name: (S, K)})."""
    grid = speed_grid(envelope)
    base = steady_inputs(field, pts)
    kappa, dkds = base["kappa"], base["dkds"]
    rows = {}
    for i, v in enumerate(grid):
        zero = np.zeros_like(kappa)
        q = {"z3": np.full_like(kappa, v), "z4": zero, "z6": v * kappa, "a1": zero, "a2": v * v * dkds}
        m = row_margins(q, envelope, reserve, error_radius)
        for name in CONSTANT_SPEED_ROWS:
            rows.setdefault(name, np.empty((len(grid), len(kappa))))[i] = m[name]
    worst = np.max([np.max(np.where(np.isnan(r), np.inf, r), axis=1) for r in rows.values()], axis=0)
    return grid, worst, rows


def _points(cycle_points, owner: str) -> np.ndarray:
    pts = np.asarray(cycle_points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise ValueError(f"{owner}: parameter 'cycle_points' must have shape (K >= 1, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{owner}: parameter 'cycle_points' must be finite")
    return pts


def _failure(field, pts, envelope, v, reserve, error_radius, grid, worst, rows) -> str:
    """The message naming the worst row at speed v: value, bound, where, and a grid speed that fits."""
    i = int(np.argmin(np.abs(grid - v))) if np.any(np.isclose(grid, v)) else None
    if i is None:
        zero = np.zeros(len(pts))
        b = steady_inputs(field, pts)
        q = {"z3": np.full(len(pts), v), "z4": zero, "z6": v * b["kappa"], "a1": zero, "a2": v * v * b["dkds"]}
        m = row_margins(q, envelope, reserve, error_radius)
        cur = {n: m[n] for n in CONSTANT_SPEED_ROWS}
    else:
        cur = {n: r[i] for n, r in rows.items()}
    name, k = max(((n, int(np.nanargmax(np.where(np.isnan(r), np.inf, r)))) for n, r in cur.items()),
                  key=lambda t: np.where(np.isnan(cur[t[0]][t[1]]), np.inf, cur[t[0]][t[1]]))
    b = steady_inputs(field, pts[k], speed=v)
    label, key = _ROW_VALUE[name]
    g = envelope.envelope_gain
    val = {"turn_coupled": abs(b["z6"] + b["a2"] / g), "accel_coupled_hi": b["z4"] + b["a1"] / g,
           "accel_coupled_lo": b["z4"] + b["a1"] / g}.get(name)
    if val is None:
        val = abs(b[key]) if label.startswith("|") else b[key]
    unit = ROW_INFO[name][1]
    cmp = "<" if name == "speed_lo" or name == "accel_coupled_lo" else ">"
    fits = grid[worst < 0]
    fit = (f"v = {fits.max():.2f} m/s fits" if len(fits) else
           "no speed on the 0.05 m/s grid fits")
    return (f"backup at v = {v:.4g} m/s needs {label} = {float(val):.4g} {unit} {cmp} "
            f"{_bound_text(name, envelope, reserve, error_radius)} [row {name}] at y = "
            f"[{pts[k, 0]:.4g}, {pts[k, 1]:.4g}]; {fit}")


def pick_speed(field, cycle_points, envelope: Envelope, reserve: float = 0.25, error_radius: float = 0.1) -> float:
    """[m/s] the largest v on the 0.05 m/s grid at which the steady inputs of Ψ_v at every cycle point fit
    the envelope minus ``reserve`` with the speed band [v_min + ε, (1 − ρ)·v_max − ε], ε = ``error_radius``
    (design §2.2, §2.3 "How certify picks v"). Float pre-check on points, not a proof.

    ``field``: the map's field Ψ (its streamlines); ``cycle_points``: (K, 2) points of its limit cycle [m];
    ``reserve`` ρ in [0, 1); ``error_radius`` ε ≥ 0 [m/s]. Raises :class:`EnvelopeError` when no grid speed
    fits, naming the bound that fails at the lowest candidate speed of the band, where, the value, and the
    largest speed fitting the turn rows if that lies below the band.
    """
    rho, eps = _check_reserve("pick_speed", reserve, error_radius)
    pts = _points(cycle_points, "pick_speed")
    grid, worst, rows = _fit_table(field, pts, envelope, rho, eps)
    ok = worst < 0          # strict: a row with no margin cannot be proved with outward rounding
    if ok.any():
        v = float(grid[ok].max())
        log.info("pick_speed: v = %.2f m/s (worst row margin %.3g)", v, float(worst[ok][-1]))
        return v
    # explain at the lowest speed inside the band (or the band itself if it is empty)
    in_band = grid[(grid >= envelope.min_speed + eps) & (grid <= (1 - rho) * envelope.max_speed - eps)]
    v = float(in_band.min()) if len(in_band) else float(envelope.min_speed + eps)
    msg = _failure(field, pts, envelope, v, rho, eps, grid, worst, rows)
    turn = np.max([np.max(rows[n], axis=1) for n in ("turn_rate", "turn_accel", "turn_coupled")], axis=0) < 0
    if turn.any() and (len(in_band) == 0 or grid[turn].max() < v):
        msg += (f" (the turn bounds hold up to v = {grid[turn].max():.2f} m/s, below the speed band "
                f"[{envelope.min_speed + eps:.4g}, {(1 - rho) * envelope.max_speed - eps:.4g}] m/s)")
    raise EnvelopeError(msg)


def check_speed(field, cycle_points, envelope: Envelope, speed: float, reserve: float = 0.25,
                error_radius: float = 0.1) -> None:
    """Raise :class:`EnvelopeError` unless the steady inputs of Ψ_v (v = ``speed`` [m/s], finite > 0) at every
    cycle point fit the envelope minus ``reserve`` with the speed band (the rows of :func:`pick_speed`);
    the message names the bound, where, the value and the largest grid speed that fits."""
    v = _positive("check_speed", "speed", speed)
    rho, eps = _check_reserve("check_speed", reserve, error_radius)
    pts = _points(cycle_points, "check_speed")
    b = steady_inputs(field, pts)
    zero = np.zeros(len(pts))
    q = {"z3": np.full(len(pts), v), "z4": zero, "z6": v * b["kappa"], "a1": zero, "a2": v * v * b["dkds"]}
    m = row_margins(q, envelope, rho, eps)
    if all(np.all(m[n] < 0) for n in CONSTANT_SPEED_ROWS):     # strict, as pick_speed
        return
    grid, worst, rows = _fit_table(field, pts, envelope, rho, eps)
    raise EnvelopeError(_failure(field, pts, envelope, v, rho, eps, grid, worst, rows))
