"""Viable subset V of a follow set: cells from which the Ψ-flow provably never leaves.

The paper stops at "a reachability analysis could be performed to find viable
domains". This is it, as a discrete abstraction of the flow on the INSIDE cells
of a paving (greatest fixed point):

1. INSIDE boxes are split into cells no wider than ``cell_size``.
2. Every cell's flow over a horizon τ is enclosed rigorously, all cells at once:
   an interval Taylor method (order K; its coefficients f^[k] and ∂f^[k]/∂y from the
   symbolic Lie derivatives for polynomial fields, by interval Taylor-mode AD of the
   ODE for rational ones, :mod:`followset.interval.taylor`) with a
   verified a-priori enclosure per step and QR-Lohner wrapping control: the one
   integrator of :class:`followset.validated.QRLohner`, batched over the cells. The
   set at each step end is a rotated rectangle ŷ + Q·[r] (the Lohner set); what is swept in between lies in
   the convex hull of two consecutive ones grown by the chord bound h²/8·max|ÿ|.
3. Tube: every cell whose swept sets are not all inside the follow set's INSIDE
   cells is dropped (a static test).
4. Fixed point: remove every cell whose image at τ (a rotated rectangle) is not
   covered by the cells still kept; repeat until nothing changes.

Why the result is viable: from any y in a kept cell the trajectory stays in the
INSIDE paving over [0, τ] (3.) and is, at τ, in some kept cell (4.) — and so on,
for all time: the robot following Ψ from V satisfies every constraint forever.
(Between the multiples of τ the trajectory may pass through INSIDE cells that are
not in V; it is safe there and back in V at the next multiple.)

Two choices make the fixed point keep a useful set rather than erode to nothing:
the tube is tested against the *static* INSIDE set (a tube overhanging into a
removed neighbour would otherwise remove every cell on the rim, iteration after
iteration), and images are tested as the Lohner *rectangles*, not their bounding
boxes (Van der Pol's flow is strongly sheared: the image box of a cell is 1.5-2.6
cells wide where the true image is a thin rotated rectangle). The horizon is a
fraction of the field's period so that the flow's contraction towards its
attractor absorbs the one-cell granularity of the abstraction.

Robust viable set (design docs/design/shield_proof.md §3.4, assumption A7). With ``disturbance`` ε
[m/s] and ``speed`` v [m/s] the flow is the trailer's tracking of the constant-speed field
Ψ_v = v·Ψ/|Ψ| (same streamlines) with a bounded error:

    ẏ = Ψ_v(y) + d(t),   d measurable, |d(t)|₂ ≤ ε   (t: real time; Ψ ≠ 0 along the solution).

The rescaling ds/dt = v/|Ψ(y)| (> 0, a bijection t ↔ s along a solution) turns it into

    dy/ds = Ψ(y) + u(s),   |u(s)|₂ = (|Ψ(y)|/v)·|d| ≤ η·|Ψ(y(s))|₂,   η = ε/v (rounded up)        (R)

in the time s of Ψ = ``field``, so the Taylor machinery of Ψ is reused; only η enters (V(ε, v) depends
on ε/v alone). Each Taylor step proves, by a Grönwall / one-sided Lipschitz bound
(:meth:`followset.validated.QRLohner.disturb`), that every solution of (R) stays within δ_j of the
undisturbed solution from the same start over the step, and inside an a-priori box B_j; the Lohner set
grows by δ_j (and keeps contracting it in later steps), and so do the swept polygons
(:meth:`FlowEnclosures.sweep_queries`). The fixed point is unchanged. **Statement proved**: from any y
in a kept cell, every solution of (R) stays in the INSIDE boxes for all s ≥ 0 and lies in a kept cell at
every s = kτ (τ = ``horizon``, in s-time; in real time at the instants t_k with s(t_k) = kτ, which depend
on the solution); every real-time solution of the disturbed Ψ_v-flow is one of them after rescaling (and
s(t) → ∞ as t → ∞ on the bounded INSIDE set where |Ψ| is bounded), so it stays in INSIDE for all t ≥ 0.

Real time (``time="real"``, the route for A7). The rescaling above multiplies the disturbance by
|Ψ|/v along a streamline, and its Grönwall bound uses μ₂(JΨ) with |Ψ| up to 9 m/s on the paper rim:
V(ε, v) is empty there for ε/v ≥ 0.005. With ``time="real"`` the inclusion is integrated as it is,

    ẏ = Ψ_v(y) + d(t),   d measurable, |d(t)|₂ ≤ ε,   Ψ_v = :func:`real_time_field` (Ψ, v)        (D)

in real time t [s], with the *absolute* bound ε (:meth:`followset.validated.QRLohner.step` with
``absolute`` = ε: Grönwall with μ₂(JΨ_v), which is v times curvature terms, not |Ψ|). Ψ_v's Taylor
coefficients and their Jacobians come from interval Taylor-mode AD with the square-root opcode
(:mod:`followset.interval.taylor`, :func:`followset.validated.taylor_coefficients` with "ad"); the
horizon τ and the step are real seconds (default :func:`real_time_horizon`: the time to travel
:data:`REAL_TIME_CELLS` cells at v, and τ / :data:`REAL_TIME_STEPS`). Tube test, image test and fixed
point are the same. **Statement proved** (time="real"), for the kept cells V and the INSIDE boxes R:
for every y0 in V and every solution y of (D) with y(0) = y0, y(t) ∈ R for all t ≥ 0 and y(kτ) ∈ V for
every integer k ≥ 0 (τ in real time, the same instants for every solution). Assumptions: (i) Ψ ≠ 0 on
every region the enclosures touch — not assumed but checked: where |Ψ|² may vanish over a box the AD's
square root (domain u_0 > 0) returns the whole line, the a-priori enclosure cannot be verified, the cell
is not ``ok`` and is never kept; (ii) d is measurable with |d(t)|₂ ≤ ε (2-norm; a box [−ε, ε]² of
tracking errors needs ε·√2 here); (iii) R's INSIDE boxes are the proven follow set (their own proof).
Proof: as for (R), with :meth:`followset.validated.QRLohner.disturb`'s (G) for each step (now in real
time), the sweeps of :meth:`FlowEnclosures.sweep_queries` on [jh, (j+1)h] and induction over k.

Coverage "polygon ⊆ ∪ cells" is tested on a raster of the search box, row by row
(:meth:`followset.raster.Raster.covered_sweeps`, numba): exact for cells (they sit on the raster),
conservative for the polygons (their row ranges are rounded outward).

**Early refutation** (``must_cover``, :func:`_refute_cover`). A caller that can use V only if it covers
given boxes (the certificate's tail proof: the limit cycle's tube) learns that it cannot on a few cells:
enclose the cells meeting the boxes, then, layer by layer, the cells their images may touch, and run the
fixed point over the enclosed cells K with every other cell counted as kept. That optimistic fixed point
contains V ∩ K (V ∩ K is a post-fixed point of it), and every cell meeting the boxes is in K, so if it
does not cover the boxes, V does not. Measured on paper's 13 m loiter (R 17 299 cells, both routes
empty): refuted on 1 160-1 530 cells, 1.6 s and 1.9 s instead of 6.1 s and 14.3 s; when V does cover
the boxes (the 18 m loiter) the same V, at a cost within the machine's noise (±1 s of ~7 s): the enclosures
of the explored cells are reused, only the three batches' fixed costs and the optimistic fixed points are added.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from time import perf_counter

import numpy as np

from . import interval as ia
from .budget import check_boxes, check_time
from .fields import ConstantSpeed, VectorField
from .interval.rounding import up
from .paving import Paving
from .raster import BoxIndex, Raster, cells_meeting
from .sivia import bisect
from .validated import LohnerState, QRLohner, taylor_coefficients

__all__ = ["viable_set", "ViableSet", "split_cells", "flow_enclosures", "FlowEnclosures", "disturbance_ratio",
           "real_time_field", "real_time_horizon", "TIME_MODES", "REAL_TIME_CELLS", "REAL_TIME_STEPS"]

log = logging.getLogger(__name__)

#: How f^[k] are enclosed by default (:func:`followset.validated.taylor_coefficients`): "auto" is AD
#: for polynomial and rational fields (:func:`followset.validated.auto_ad`), the symbolic Lie derivatives
#: for the others
COEFFICIENTS = "auto"
#: a-priori enclosure tries per step; a cell still unverified after them is dropped
APRIORI_ITERATIONS = 4
#: how time is measured in the flow enclosures: "rescaled" (the time s of Ψ, relative disturbance ε/v:
#: inclusion (R)) or "real" (real time t of Ψ_v = v·Ψ/|Ψ|, absolute disturbance ε: inclusion (D))
TIME_MODES = ("rescaled", "real")
#: default real-time horizon: the time [s] to travel this many cells at speed v (:func:`real_time_horizon`)
REAL_TIME_CELLS = 8
#: default real-time Taylor steps per horizon (dt = horizon / REAL_TIME_STEPS)
REAL_TIME_STEPS = 32


def _check_time_mode(time, where: str) -> str:
    if not isinstance(time, str) or time not in TIME_MODES:
        raise ValueError(f"{where}: parameter 'time' must be one of {TIME_MODES}, got {time!r}")
    return time


def real_time_field(field: VectorField, speed, where: str = "real_time_field") -> ConstantSpeed:
    """Ψ_v = ConstantSpeed(Ψ, v): the field integrated in real time by ``time="real"``.

    Domain: ``field`` a VectorField Ψ (a ConstantSpeed is replaced by its base: same streamlines);
    ``speed`` v [m/s] finite > 0 (None: ``field``'s own speed if it is a ConstantSpeed). ``ValueError``
    naming the parameter otherwise."""
    if not isinstance(field, VectorField):
        raise ValueError(f"{where}: parameter 'field' must be a VectorField, got {type(field).__name__}")
    if speed is None and isinstance(field, ConstantSpeed):
        speed = field.speed
    if speed is None or isinstance(speed, bool) or not isinstance(speed, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(float(speed)) and float(speed) > 0):
        raise ValueError(f"{where}: parameter 'speed' must be a finite number > 0 [m/s] (the trailer speed v of "
                         f"Ψ_v) with time='real', got {speed!r}")
    base = field.base if isinstance(field, ConstantSpeed) else field
    return ConstantSpeed(base, float(speed))


def real_time_horizon(field: VectorField, speed, cell_size, rule: str = "cells") -> float:
    """Horizon τ [s] in real time for ``time="real"`` (a free choice: the proof holds for any τ > 0).

    ``rule="cells"``: τ = REAL_TIME_CELLS·cell_size / v (the time to travel 8 cells at v);
    ``rule="period"``: τ = (period of the limit cycle travelled at v) / 6 = cycle length / (6 v)
    (float, :attr:`followset.fields.ConstantSpeed.period`; raises if the field has no known cycle).
    Domain: ``speed`` v [m/s] finite > 0, ``cell_size`` [m] finite > 0, ``rule`` "cells" or "period"."""
    fv = real_time_field(field, speed, "real_time_horizon")
    if isinstance(cell_size, bool) or not isinstance(cell_size, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(float(cell_size)) and float(cell_size) > 0):
        raise ValueError(f"real_time_horizon: parameter 'cell_size' must be a finite number > 0 [m], got {cell_size!r}")
    if rule == "cells":
        return REAL_TIME_CELLS * float(cell_size) / fv.speed
    if rule == "period":
        return float(fv.period) / 6.0
    raise ValueError(f"real_time_horizon: parameter 'rule' must be 'cells' or 'period', got {rule!r}")


def split_cells(boxes: np.ndarray, cell_size: float) -> np.ndarray:
    """Bisect boxes (K, 2, 2) (:func:`followset.sivia.bisect`: widest side first) until no side exceeds
    ``cell_size``."""
    out = []
    todo = np.asarray(boxes, dtype=float)
    while len(todo):
        check_boxes(sum(map(len, out)) + len(todo), "viable_set", f"INSIDE boxes split to cells <= {cell_size:g} m")
        big = (todo[:, :, 1] - todo[:, :, 0]).max(axis=1) > cell_size
        out.append(todo[~big])
        todo = bisect(todo[big])
    return np.concatenate(out) if out else np.zeros((0, 2, 2))


def disturbance_ratio(disturbance, speed, where: str = "flow_enclosures") -> float:
    """η = ε/v rounded up [-] (0.0 for ε = 0): the relative disturbance of the rescaled inclusion (R).

    Domain: ``disturbance`` ε [m/s] finite ≥ 0; ``speed`` v [m/s] None or finite > 0, required (not
    None) when ε > 0. ``ValueError`` naming the parameter and the value otherwise.
    """
    for name, v in (("disturbance", disturbance), ("speed", speed)):
        if v is None and name == "speed":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{where}: parameter {name!r} must be a number [m/s], got {v!r}")
    eps = float(disturbance)
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"{where}: parameter 'disturbance' must be a finite number >= 0 [m/s], got {disturbance!r}")
    if speed is not None and not (math.isfinite(float(speed)) and float(speed) > 0):
        raise ValueError(f"{where}: parameter 'speed' must be a finite number > 0 [m/s], got {speed!r}")
    if eps == 0.0:
        return 0.0
    if speed is None:
        raise ValueError(f"{where}: parameter 'speed' is required (the trailer speed v [m/s] of Ψ_v) when "
                         f"'disturbance' > 0, got disturbance={disturbance!r}, speed=None")
    return float((ia.Interval(eps) / ia.Interval(float(speed))).hi)


def flow_enclosures(field: VectorField, cells: np.ndarray, horizon: float, dt: float,
                    order: int = 4, n_sub: int = 2, coefficients: str | None = None,
                    tubes: bool = True, disturbance: float = 0.0, speed: float | None = None,
                    time: str = "rescaled") -> "FlowEnclosures":
    """Lohner sets, chord bounds, image and (``tubes``) tube boxes of the flow from each cell over
    [0, horizon], all cells at once (:class:`followset.validated.QRLohner`, fixed steps h ≤ dt).

    ``ok`` marks the cells for which every step's a-priori enclosure was verified and every
    result is finite; elsewhere nothing is claimed. ``tubes=False`` skips the tube boxes
    (``tube_lo``/``tube_hi`` are then empty (N, 0, 2)): the viable set and the certificate
    check the swept Lohner sets (:meth:`FlowEnclosures.sweep_queries`), not the boxes.

    ``disturbance`` ε [m/s] (finite ≥ 0) and ``speed`` v [m/s] (finite > 0, required when ε > 0):
    enclose every solution of the rescaled inclusion (R) of the module docstring,
    dy/ds = Ψ(y) + u(s), |u(s)|₂ ≤ (ε/v)·|Ψ(y(s))|₂, in the time s of Ψ = ``field``
    (:meth:`followset.validated.QRLohner.disturb`, ``deviation`` δ_j per step). ε = 0 (the default):
    exactly the undisturbed computation, whatever ``speed``.

    ``time="real"``: ``horizon`` and ``dt`` are real time [s]; the flow is that of Ψ_v =
    :func:`real_time_field` (``field``, v) (``speed`` required) and, with ε > 0, every solution of the
    inclusion (D) of the module docstring, ẏ = Ψ_v(y) + d(t), |d(t)|₂ ≤ ε, is enclosed (absolute
    disturbance: :meth:`QRLohner.step` with ``absolute`` = ε). Coefficients default to "ad" there
    (Taylor-mode AD with the square root of |Ψ|; cells where |Ψ| may vanish get whole-line
    coefficients, so their a-priori enclosure fails and they are not ``ok``).
    """
    time = _check_time_mode(time, "flow_enclosures")
    method = (COEFFICIENTS if time == "rescaled" else "ad") if coefficients is None else coefficients
    if method not in ("auto", "ad", "symbolic"):
        raise ValueError(f"flow_enclosures: parameter 'coefficients' must be 'auto', 'ad' or 'symbolic', "
                         f"got {method!r}")
    absolute = 0.0
    if time == "real":
        field = real_time_field(field, speed, "flow_enclosures")
        speed = field.speed
    eta = disturbance_ratio(disturbance, speed)          # also checks 'disturbance'
    if time == "real":
        absolute, eta = float(disturbance), 0.0
    cf = taylor_coefficients(field, order, method)
    # real time: the "tight" a-priori candidate (both rules are rigorous; the AD of Ψ_v overestimates fast as
    # the candidate box grows, so the rescaled route's grow-by-the-widest-side rule fails more steps)
    lohner = QRLohner(cf, APRIORI_ITERATIONS, tight=(time == "real"))
    if eta > 0 or absolute > 0:
        lohner.first = taylor_coefficients(field, 1, method)     # Ψ, JΨ for the deviation bound
    N = len(cells)
    n_steps = max(1, int(math.ceil(horizon / dt - 1e-9)))
    h = horizon / n_steps
    state = LohnerState.from_boxes(cells)
    ok = np.ones(N, dtype=bool)
    n_tube = n_steps * n_sub if tubes else 0
    tube_lo = np.empty((N, n_tube, 2))
    tube_hi = np.empty_like(tube_lo)
    # Lohner sets ŷ + Q·[r] at the step ends, as rotated rectangles c + Q·[−e, e]
    rect_c = np.empty((N, n_steps + 1, 2))
    rect_Q = np.empty((N, n_steps + 1, 2, 2))
    rect_e = np.empty((N, n_steps + 1, 2))
    chord = np.empty((N, n_steps, 2))   # h²/8 · max|ÿ| over the step (interpolation error bound)
    deviation = np.zeros((N, n_steps)) if (eta > 0 or absolute > 0) else None   # δ_j [m] of the disturbed steps
    rect_c[:, 0] = np.stack([0.5 * (cells[:, 0, 0] + cells[:, 0, 1]), 0.5 * (cells[:, 1, 0] + cells[:, 1, 1])], 1)
    rect_Q[:, 0] = np.eye(2)
    rect_e[:, 0] = np.stack([up(0.5 * (cells[:, 0, 1] - cells[:, 0, 0])),
                             up(0.5 * (cells[:, 1, 1] - cells[:, 1, 0]))], 1)
    H8 = ia.sqr(ia.Interval(h)) / 8.0
    rho = None          # the deviation bound's first radius guess, from the step before (QRLohner.next_rho)
    with np.errstate(all="ignore"):
        for j in range(n_steps):
            check_time("viable_set", f"flow enclosures of {N} cells, step {j} of {n_steps}")
            # one of the two is 0: absolute ε in real time, relative ε/v in the field's time
            st = lohner.step(state, h, active=ok, absolute=absolute, relative=eta, rho=rho)
            if st.deviation is not None:
                rho = lohner.next_rho(st)
            ok &= st.verified
            # ÿ = 2·f^[2] along the undisturbed flow: |ÿ| over its a-priori box bounds its chord deviation on
            # the step (disturbed: the solution is within δ_j of that flow's, see sweep_queries)
            B = st.apriori if st.apriori_flow is None else st.apriori_flow
            if deviation is not None:
                deviation[:, j] = st.deviation
            ydd = cf.second(np.ascontiguousarray(B[:, :, 0]), np.ascontiguousarray(B[:, :, 1]))
            for i in range(2):
                chord[:, j, i] = (H8 * (2.0 * ia.absolute(ia.Interval(ydd[:, i, 0], ydd[:, i, 1])))).hi
            if tubes:
                sub = st.sub_boxes(n_sub)
                tube_lo[:, j * n_sub:(j + 1) * n_sub] = sub[:, :, :, 0]
                tube_hi[:, j * n_sub:(j + 1) * n_sub] = sub[:, :, :, 1]
            state = st.state
            ok &= st.finite
            # rectangle: centre ŷ + Q·mid(r), half-extents rad(r) (rounded up)
            r1 = ia.Interval(state.r[:, 0, 0], state.r[:, 0, 1])
            r2 = ia.Interval(state.r[:, 1, 0], state.r[:, 1, 1])
            mr = np.stack([r1.mid, r2.mid], 1)
            rect_c[:, j + 1] = state.center + np.einsum("nij,nj->ni", state.basis, mr)
            rect_Q[:, j + 1] = state.basis
            rect_e[:, j + 1] = np.stack([up(np.maximum(r1.hi - mr[:, 0], mr[:, 0] - r1.lo)),
                                         up(np.maximum(r2.hi - mr[:, 1], mr[:, 1] - r2.lo))], 1)
    img_lo = state.box[:, :, 0].copy()
    img_hi = state.box[:, :, 1].copy()
    ok &= np.all(np.isfinite(img_lo) & np.isfinite(img_hi), axis=1)
    ok &= np.all(np.isfinite(tube_lo) & np.isfinite(tube_hi), axis=(1, 2))
    ok &= np.all(np.isfinite(rect_c), axis=(1, 2)) & np.all(np.isfinite(rect_e), axis=(1, 2))
    ok &= np.all(np.isfinite(chord), axis=(1, 2))
    if deviation is not None:
        ok &= np.all(np.isfinite(deviation), axis=1)
    return FlowEnclosures(tube_lo, tube_hi, img_lo, img_hi, ok, rect_c, rect_Q, rect_e, chord, deviation, time)


@dataclasses.dataclass
class FlowEnclosures:
    """Rigorous enclosures of the flow from N cells (see :func:`flow_enclosures`)."""

    tube_lo: np.ndarray   # (N, S, 2) tube boxes: y(t) for t in the s-th sub-interval (S = 0: not computed)
    tube_hi: np.ndarray
    img_lo: np.ndarray    # (N, 2) box holding y(horizon)
    img_hi: np.ndarray
    ok: np.ndarray        # (N,) every a-priori enclosure verified, all finite
    rect_c: np.ndarray    # (N, J+1, 2) Lohner set at step end j: c + Q·[−e, e]
    rect_Q: np.ndarray    # (N, J+1, 2, 2)
    rect_e: np.ndarray    # (N, J+1, 2)
    chord: np.ndarray     # (N, J, 2) |y(t) − chord| bound on step j (h²/8·max|ÿ|)
    deviation: np.ndarray | None = None   # (N, J) δ_j [m], disturbed enclosures only (None: ε = 0)
    time: str = "rescaled"                # "rescaled": s-time of Ψ; "real": real time of Ψ_v (TIME_MODES)

    def sweep_queries(self):
        """Per cell, J sweep polygons (step j: conv of two congruent rectangles) + the image.

        Returns (owner, c0, c1, Q, e): the set swept on step j lies in
        conv((c0 + Q·[−e, e]) ∪ (c1 + Q·[−e, e])) — the Lohner sets at both ends
        written in the frame of the first, grown to common extents and by the
        chord bound (linear interpolation error of each trajectory); the last row
        of each cell is its image rectangle at the horizon (c0 = c1).

        Disturbed enclosures: e grows by δ_j too. A solution y of the inclusion with y(s_j) = y0 in
        the Lohner set L_j is within δ_j of the undisturbed x with x(s_j) = y0 (:meth:`QRLohner.disturb`);
        x(s_{j+1}) ∈ L_{j+1} (L_{j+1} ⊃ the undisturbed image), so x lies in conv(L_j ∪ L_{j+1}) grown by
        the chord bound of the undisturbed flow, and y in that set grown by the disc of radius δ_j
        (⊂ Q·[−δ_j, δ_j]², Q orthonormal up to the frame slack below).
        """
        N, J1 = self.rect_c.shape[:2]
        J = J1 - 1
        Q0 = self.rect_Q[:, :-1]                                   # (N, J, 2, 2)
        Q1 = self.rect_Q[:, 1:]
        R = np.abs(np.einsum("njki,njkl->njil", Q0, Q1))          # |Q0ᵀ Q1|
        e1 = np.einsum("njil,njl->nji", R, self.rect_e[:, 1:])
        m = np.einsum("njki,njk->nji", np.abs(Q0), self.chord)     # |Q0ᵀ|·chord
        e = np.maximum(self.rect_e[:, :-1], e1) + m
        if self.deviation is not None:
            e = e + self.deviation[:, :, None]
        e = e * (1 + 1e-9) + 1e-9                                   # float slack of the frame change
        c0, c1 = self.rect_c[:, :-1], self.rect_c[:, 1:]
        owner = np.repeat(np.arange(N), J + 1)
        C0 = np.concatenate([c0, self.rect_c[:, -1:]], axis=1).reshape(-1, 2)
        C1 = np.concatenate([c1, self.rect_c[:, -1:]], axis=1).reshape(-1, 2)
        QQ = np.concatenate([Q0, self.rect_Q[:, -1:]], axis=1).reshape(-1, 2, 2)
        EE = np.concatenate([e, self.rect_e[:, -1:] * (1 + 1e-9) + 1e-9], axis=1).reshape(-1, 2)
        return owner, C0, C1, QQ, EE


# ------------------------------------------------------------------ result
@dataclasses.dataclass
class ViableSet:
    """Cells (K, 2, 2) of a follow set from which the Ψ-flow provably stays in the cells."""

    cells: np.ndarray
    box: np.ndarray
    field: VectorField
    horizon: float
    stats: dict
    disturbance: float = 0.0       # ε [m/s] of the robust set (R) (0: the undisturbed flow)
    speed: float | None = None     # v [m/s] of Ψ_v = v·Ψ/|Ψ| that ε refers to
    time: str = "rescaled"         # how ``horizon`` and the flow are timed (:data:`TIME_MODES`)

    @property
    def area(self) -> float:
        c = self.cells
        return float(np.prod(c[:, :, 1] - c[:, :, 0], axis=1).sum()) if len(c) else 0.0

    def contains(self, points) -> np.ndarray:
        """True where a point lies in a kept (closed) cell."""
        return BoxIndex.of(self, "cells").contains(points)

    def plot(self, ax=None, color="#1f4fff", label="viable set V", alpha=0.45):
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
        if ax is None:
            _, ax = plt.subplots(figsize=(7, 7))
        c = self.cells
        if len(c):
            verts = np.stack([np.stack([c[:, 0, 0], c[:, 1, 0]], 1), np.stack([c[:, 0, 1], c[:, 1, 0]], 1),
                              np.stack([c[:, 0, 1], c[:, 1, 1]], 1), np.stack([c[:, 0, 0], c[:, 1, 1]], 1)], 1)
            ax.add_collection(PolyCollection(verts, facecolors=color, edgecolors="none", alpha=alpha,
                                             label=label))
        ax.set_xlim(self.box[0])
        ax.set_ylim(self.box[1])
        ax.set_aspect("equal")
        return ax


#: closure layers :func:`_refute_cover` explores before it hands the remaining cells to the full computation
#: (each layer is a batch of enclosures with a fixed cost of ~0.1 s; measured on paper's loiters: the layers
#: after the third add < 2 % of the cells)
REFUTE_LAYERS = 3


def _place(parts, n: int) -> FlowEnclosures:
    """One :class:`FlowEnclosures` of ``n`` cells from ``parts`` [(cell indices, enclosures of those cells)]
    that together hold every index once (each cell's enclosure is computed from that cell alone)."""
    first = parts[0][1]
    out = {}
    for f in dataclasses.fields(FlowEnclosures):
        v = getattr(first, f.name)
        if not isinstance(v, np.ndarray):
            out[f.name] = v
            continue
        a = np.empty((n,) + v.shape[1:], dtype=v.dtype)
        for idx, fe in parts:
            a[idx] = getattr(fe, f.name)
        out[f.name] = a
    return FlowEnclosures(**out)


def _image_queries(n_cells: int, J1: int) -> np.ndarray:
    """Indices of the image rows among :meth:`FlowEnclosures.sweep_queries`' rows of ``n_cells`` cells (J1 rows per
    cell, cell by cell: J sweeps, then the image)."""
    return np.arange(n_cells) * J1 + (J1 - 1)


def _gfp(raster: Raster, ranges, keep, owner, img_q, C0, C1, QQ, EE, max_iter: int) -> int:
    """The greatest fixed point, in place on ``keep``: drop every kept cell whose image (sweep queries ``img_q``)
    is not covered by the kept cells, until none is dropped. The raster must hold exactly ``keep``'s cells.
    Returns the iterations."""
    it = 0
    while it < max_iter:
        check_time("viable_set", f"fixed point iteration {it}, {int(keep.sum())} of {len(keep)} cells kept")
        it += 1
        idx = img_q[keep[owner[img_q]]]
        bad = ~raster.covered_sweeps(C0[idx], C1[idx], QQ[idx], EE[idx])
        drop = np.unique(owner[idx[bad]])
        log.debug("viable_set iteration %d: removing %d of %d cells", it, drop.size, int(keep.sum()))
        if drop.size == 0:
            return it
        keep[drop] = False
        raster.remove(ranges[drop])
    raise RuntimeError(f"viable_set: no fixed point after max_iter={max_iter} iterations")


def _static_ok(raster: Raster, fe: FlowEnclosures, sweeps) -> np.ndarray:
    """Cells whose enclosures are verified and whose swept sets (not the image) stay in the good pixels of
    ``raster`` (all candidate cells): the static half of the viability test."""
    owner, C0, C1, QQ, EE = sweeps
    n = len(fe.ok)
    is_image = np.zeros(len(owner), dtype=bool)
    is_image[_image_queries(n, C0.shape[0] // max(n, 1))] = True
    tube_q = np.nonzero(~is_image & fe.ok[owner])[0]
    tube_bad = ~raster.covered_sweeps(C0[tube_q], C1[tube_q], QQ[tube_q], EE[tube_q])
    keep = fe.ok.copy()
    keep[np.unique(owner[tube_q[tube_bad]])] = False
    return keep


def _refute_cover(cells, ranges, raster: Raster, must_cover, enclose, max_iter: int):
    """Decide early that :func:`viable_set`'s V cannot cover the boxes ``must_cover``: (True if it cannot,
    the enclosures computed as [(cell indices, enclosures, static test of those cells)]).

    Layer 0 holds the cells meeting a ``must_cover`` box; layer k + 1 the cells that the images of layer k's
    cells passing the static test may touch (meeting the image rectangle's bounding box grown by one pixel:
    :func:`followset.raster.covered_sweeps` reads no pixel outside it), up to :data:`REFUTE_LAYERS` layers.
    After each layer, with K the cells enclosed so far and O the others, the fixed point runs over K's
    cells with every cell of O counted as kept (an upper bound: O is never dropped).
    **Claim**: that optimistic fixed point U contains V ∩ K. (V ∩ K is a post-fixed point of it: a cell of
    V has its image covered by cells of V, each in V ∩ K or in O.) Every cell meeting ``must_cover`` is in
    K, so if U does not cover ``must_cover``, V does not either: the answer True is exact. False only means
    "not refuted here"."""
    n = len(cells)
    lo, hi = must_cover[:, :, 0], must_cover[:, :, 1]
    raster.build(ranges, np.ones(n, dtype=bool))       # every candidate cell: the static test reads it
    if not raster.covered(lo, hi).all():
        return True, []                                # the candidate cells themselves do not cover it
    optimistic = Raster(raster.root, raster.g)
    pix = np.full(tuple(int(v) for v in raster.n), -1, dtype=np.int64)
    for i, ((i0, i1), (j0, j1)) in enumerate(ranges):
        pix[i0:i1, j0:j1] = i

    def meeting(blo, bhi):
        a = np.floor((blo - raster.root[:, 0]) / raster.g).astype(np.int64) - 1
        b = np.floor((bhi - raster.root[:, 0]) / raster.g).astype(np.int64) + 2
        hit = np.zeros(n, dtype=bool)
        cells_meeting(pix, np.ascontiguousarray(a), np.ascontiguousarray(b), hit)
        return np.nonzero(hit)[0]

    in_k = np.zeros(n, dtype=bool)
    static = np.zeros(n, dtype=bool)
    frontier = meeting(lo, hi)
    parts = []
    for layer in range(REFUTE_LAYERS):
        if not len(frontier):
            break
        in_k[frontier] = True
        fe = enclose(cells[frontier])
        sw = fe.sweep_queries()
        ok = _static_ok(raster, fe, sw)
        static[frontier] = ok
        parts.append((frontier, fe, ok))
        # the optimistic fixed point over K (O kept), from the enclosures so far
        idx = np.nonzero(in_k)[0]
        fk = _place([(np.searchsorted(idx, i), f) for i, f, _ in parts], len(idx))
        owner, C0, C1, QQ, EE = fk.sweep_queries()
        img_q = _image_queries(len(idx), C0.shape[0] // len(idx))
        keep = static[idx].copy()
        good = ~in_k
        good[idx] = keep
        optimistic.build(ranges, good)
        _gfp(optimistic, ranges[idx], keep, owner, img_q, C0, C1, QQ, EE, max_iter)
        if not optimistic.covered(lo, hi).all():
            log.debug("viable_set: must_cover refuted at layer %d (%d of %d cells enclosed)", layer, len(idx), n)
            return True, parts
        img = _image_queries(len(frontier), sw[1].shape[0] // len(frontier))     # each cell's image row
        c, Q, e = sw[1][img], sw[3][img], sw[4][img]
        half = np.einsum("nij,nj->ni", np.abs(Q), e)
        fin = ok & np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(half), axis=1)
        succ = meeting((c - half)[fin], (c + half)[fin])
        frontier = succ[~in_k[succ]]
        check_time("viable_set", f"cells to cover: layer {layer}, {len(idx)} of {n} cells enclosed")
    return False, parts


def viable_set(paving: Paving, field: VectorField | None = None, cell_size: float | None = None,
               horizon: float | None = None, dt: float | None = None, order: int = 4, n_sub: int = 2,
               progress: bool | None = None, max_iter: int = 100_000, disturbance: float = 0.0,
               speed: float | None = None, time: str = "rescaled", must_cover=None) -> ViableSet:
    """Largest union of INSIDE cells (at this resolution) from which the Ψ-flow provably stays in it.

    Parameters
    ----------
    paving : Paving
        A follow set (its INSIDE boxes are the candidates).
    field : VectorField
        Ψ (default: the paving's field).
    cell_size : float
        Cells are INSIDE boxes split to at most this side [m] (default 0.5 m, ≥ 4·eps).
    horizon : float
        Flow time per abstraction step [s] (default: 1/6 of the field's period).
    dt : float
        Taylor step [s] (default: 1/120 of the field's period).
    order : int
        Taylor order K of the enclosures.
    disturbance : float
        ε [m/s] (finite ≥ 0): the robust viable set of the module docstring's (R) — every solution of
        ẏ = Ψ_v(y) + d(t), |d(t)|₂ ≤ ε, Ψ_v = v·Ψ/|Ψ|. 0 (default): the undisturbed flow, exactly as
        without the parameter.
    speed : float
        v [m/s] (finite > 0; required when ``disturbance`` > 0), the trailer speed along Ψ's
        streamlines. With ``time="rescaled"`` only ε/v enters the proof. Both are recorded in ``stats``
        and on the result.
    time : str
        "rescaled" (default, the computation of before): the time s of Ψ, inclusion (R). "real": the
        real time of Ψ_v, inclusion (D) with the absolute ε (``speed`` required); ``horizon`` and ``dt``
        are then real seconds (defaults :func:`real_time_horizon` (rule "cells") and horizon /
        REAL_TIME_STEPS). Recorded on the result and in ``stats``.
    must_cover : array (M, 2, 2), optional
        Boxes the caller needs V to cover (e.g. the validated tube of the field's limit cycle). The fixed point
        is first bounded from above on the cells nearest to them (:func:`_refute_cover`); when that bound does
        not cover them, no viable set does, and the result is empty (trivially sound) with
        ``stats["stopped"]`` saying so, at the cost of those cells' enclosures only. Otherwise the full V, the
        same cells as without the parameter (the enclosures computed are reused).
    """
    field = paving.field if field is None else field
    if field is None:
        raise ValueError("viable_set: parameter 'field' is required (the paving has none)")
    time = _check_time_mode(time, "viable_set")
    cell_size = max(0.5, 4 * float(paving.eps)) if cell_size is None else float(cell_size)
    if time == "real":
        speed = real_time_field(field, speed, "viable_set").speed   # checks 'speed' before any default uses it
        horizon = real_time_horizon(field, speed, cell_size) if horizon is None else float(horizon)
        dt = horizon / REAL_TIME_STEPS if dt is None else float(dt)
    else:
        period = float(getattr(field, "period", 2 * math.pi))
        horizon = period / 6 if horizon is None else float(horizon)
        dt = period / 120 if dt is None else float(dt)
    for name, v in (("cell_size", cell_size), ("horizon", horizon), ("dt", dt)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"viable_set: parameter {name!r} must be a finite number > 0, got {v!r}")
    eta = disturbance_ratio(disturbance, speed, "viable_set")
    disturbance = float(disturbance)
    speed = None if speed is None else float(speed)
    t0 = perf_counter()
    root = np.asarray(paving.box, dtype=float)
    cells = split_cells(paving.inside, cell_size)
    # the raster resolves cells down to side/MAX_RASTER; finer cells are dropped (sound: V shrinks)
    raster = Raster.fitting(root, cells)
    ranges, on_raster = raster.placed(cells)
    cells, ranges = cells[on_raster], ranges[on_raster]
    if len(cells) == 0:
        return ViableSet(cells, root, field, horizon, {"iterations": 0, "candidate_cells": 0,
                                                       "kept_cells": 0, "seconds": 0.0,
                                                       "disturbance": disturbance, "speed": speed, "time": time},
                         disturbance, speed, time)
    bar = None
    if progress or (progress is None and len(cells) > 20_000):
        from tqdm.auto import tqdm
        bar = tqdm(total=2, desc="viable set (flow enclosures, fixed point)", leave=False)
    n = len(cells)

    def enclose(c):
        return flow_enclosures(field, c, horizon, dt, order, n_sub, tubes=False, disturbance=disturbance,
                               speed=speed, time=time)

    base_stats = {"cell_size": cell_size, "horizon": horizon, "dt": dt, "order": order,
                  "raster": [int(v) for v in raster.n], "disturbance": disturbance, "speed": speed,
                  "disturbance_ratio": eta, "time": time}
    parts = []
    if must_cover is not None:
        must_cover = np.asarray(must_cover, dtype=float).reshape(-1, 2, 2)
        refuted, parts = _refute_cover(cells, ranges, raster, must_cover, enclose, max_iter)
        if refuted:
            explored = int(sum(len(p[0]) for p in parts))
            stats = base_stats | {"iterations": 0, "candidate_cells": int(n), "kept_cells": 0,
                                  "explored_cells": explored, "seconds": perf_counter() - t0,
                                  "stopped": f"no viable set covers must_cover: an upper bound of it over the "
                                             f"{explored} of {n} cells nearest to must_cover does not"}
            log.info("viable_set: stopped early, %s (%.2f s)", stats["stopped"], stats["seconds"])
            if bar is not None:
                bar.close()
            return ViableSet(cells[:0], root, field, horizon, stats, disturbance, speed, time)
    # (a) the tube must stay in the follow set's INSIDE cells (static: all candidate cells); the cells
    # _refute_cover enclosed come with their enclosures and this test done
    raster.build(ranges, np.ones(n, dtype=bool))
    done = np.zeros(n, dtype=bool)
    for i, _, _ in parts:
        done[i] = True
    rest = np.nonzero(~done)[0]
    sweeps = None
    if len(rest):
        fe_rest = enclose(cells[rest])
        sweeps = fe_rest.sweep_queries()
        parts = parts + [(rest, fe_rest, _static_ok(raster, fe_rest, sweeps))]
    if len(parts) == 1:                        # every cell in one batch (no must_cover, or nothing reused)
        fe = parts[0][1]
    else:
        fe = _place([p[:2] for p in parts], n)
        sweeps = fe.sweep_queries()
    keep = np.empty(n, dtype=bool)
    for i, _, ok in parts:
        keep[i] = ok
    if bar is not None:
        bar.update(1)
    owner, C0, C1, QQ, EE = sweeps
    # (b) the image at the horizon must land in kept cells: greatest fixed point
    img_q = _image_queries(n, C0.shape[0] // n)          # J sweeps + 1 image per cell
    raster.build(ranges, keep)
    it = _gfp(raster, ranges, keep, owner, img_q, C0, C1, QQ, EE, max_iter)
    if bar is not None:
        bar.update(1)
        bar.close()
    stats = base_stats | {"iterations": it, "candidate_cells": int(n), "kept_cells": int(keep.sum()),
                          "enclosure_failures": int((~fe.ok).sum()), "seconds": perf_counter() - t0}
    log.info("viable_set: %d of %d cells kept after %d iterations (%.2f s; disturbance %g m/s, speed %s m/s)",
             stats["kept_cells"], n, it, stats["seconds"], disturbance, speed)
    return ViableSet(cells[keep], root, field, horizon, stats, disturbance, speed, time)
