"""The tracking-error set E, and the interval proofs that keep the error in it (design S3, §3.1–3.3, A4).

Notation (``followset.controller``, ``followset.model``): flat state z = (y1, y2, z3, z4, z5, z6),
w = (cos z5, sin z5), w⊥ = (−sin z5, cos z5), ẏ = z3·w, ÿ = z4·w + z3z6·w⊥, M(z) = [w, z3·w⊥],
y⃛ = M(z)·a + n(z) = (a1 − z3z6²)·w + (z3a2 + 2z4z6)·w⊥. The tracking error is ξ = (e, ė) ∈ R⁴ with
e = ẏ − Ψ(y), ė = ÿ − JΨ·ẏ; β = :func:`followset.controller.beta_row` solves M·β + n = y⃛* with

    y⃛* = HΨ[ẏ, ẏ] + JΨ·ÿ − k1·ė − k0·e.                                                    (β)

Statements proved here (each with its assumptions)
---------------------------------------------------

**S1 (error dynamics, §3.1).** For any applied flat input a(t), ë = y⃛ − HΨ[ẏ, ẏ] − JΨ·ÿ, so

    ë = −k1·ė − k0·e + w(t),   w(t) = M(z(t))·(a(t) − β(z(t))),   |M·d|² = d1² + z3²·d2²,

i.e. ξ̇ = (A_c ⊗ I₂)ξ + (b ⊗ I₂)w with A_c = [[0, 1], [−k0, −k1]], b = (0, 1).

**S2 (invariant ellipsoid, §3.2; :class:`Ellipsoid`, :func:`check_ellipsoid`).** Let α > 0, Q = diag(q1, q2) ≻ 0
and P = Pᵀ ≻ 0 satisfy, exactly (rationals),

    (A_c + (α/2)I)ᵀP + P(A_c + (α/2)I) = −Q,   i.e.   A_cᵀP + PA_c + αP = −Q,             (L)

let p = P·b and κ ≥ pᵀQ⁻¹p/α. With V(ξ) = ξᵀ(P⊗I₂)ξ and any w,

    V̇ + αV = −ξᵀ(Q⊗I₂)ξ + 2ξᵀ(p⊗I₂)w ≤ (pᵀQ⁻¹p)|w|² ≤ ακ|w|²                               (S)

(complete the square: −ξᵀQ̃ξ + 2ξᵀp̃w = −|Q̃^½ξ − Q̃^-½p̃w|² + wᵀp̃ᵀQ̃⁻¹p̃w, Q̃ = Q⊗I₂, p̃ = p⊗I₂, and
p̃ᵀQ̃⁻¹p̃ = (pᵀQ⁻¹p)·I₂). Equivalently the 3×3 S-procedure matrix [[A_cᵀP + PA_c + αP, p], [pᵀ, −ακ]] is
⪯ 0: its top-left block is −Q ≺ 0 and its Schur complement is −ακ + pᵀQ⁻¹p ≤ 0. Hence, **if |w(t)| ≤ W
for a.e. t while ξ(t) ∈ E(c⁺) and c ≥ κW², then E(c) = {V ≤ c} is forward invariant**, where c⁺ > c is
any larger level: on E(c⁺), V̇ ≤ −α(V − κW²) ≤ −α(V − c). Proof: suppose V(t1) > c; let
T = sup{t ≤ t1 : V(t) ≤ c}, so V(T) = c; by continuity there is t2 ∈ (T, t1] with c < V ≤ c⁺ on (T, t2],
where V̇ ≤ −α(V − c) < 0 a.e., so V(t2) < V(T) = c: a contradiction. (This is why every enclosure
below is taken over E(c⁺) with c⁺ = c·(1 + 2⁻²⁰), :data:`E_MARGIN`.) Over E(c), for a unit u ∈ R²,
max uᵀe = √(c·(P⁻¹)₁₁) (the support function of an ellipsoid, with (e₁ ⊗ u)ᵀ(P⁻¹ ⊗ I₂)(e₁ ⊗ u) =
(P⁻¹)₁₁), so |e| ≤ √(c(P⁻¹)₁₁) = γ_e·W and |ė| ≤ √(c(P⁻¹)₂₂) = γ_ė·W at c = κW², with
γ_e² = κ(P⁻¹)₁₁, γ_ė² = κ(P⁻¹)₂₂. Everything is checked in ``fractions.Fraction`` (no rounding);
the float bounds γ_e, γ_ė, ė_max are square roots rounded UP by exact comparison, W_max rounded DOWN
(so κ·W_max² ≤ c holds exactly).

**S3 (enclosures of z and β, :func:`flat_box`, :func:`beta_box`).** For y in a box [y] and ξ in a box
[e] × [ė] (two interval components each), with ẏ = Ψ(y) + e, ÿ = JΨ(y)·ẏ + ė:
z3 = |ẏ|, w = ẏ/|ẏ| (exact range of a unit vector over a box, :func:`followset.enclosure.unit_vector_range`),
z4 = w·ÿ ∩ (ẏ·ÿ)/z3, z6 = w⊥·ÿ/z3 ∩ det(ẏ, ÿ)/z3², and β by (β) with
a1 = w·y⃛* + z3z6² (∩ (ẏ·y⃛*)/z3 + z3z6²) and a2 = (w⊥·y⃛* − 2z4z6)/z3 (∩ with det(ẏ, y⃛*)/z3 in place of
w⊥·y⃛*). Ψ, JΨ, HΨ (and ∂³Ψ below) are enclosed by ``field.interval_centered`` (mean-value ∩ natural
form) and every operation by :mod:`followset.interval` (outward rounded). Each pair of forms encloses the
same real quantity, so the intersection does too. With ``splits`` = s, each of the four error axes is
cut into s pieces (s⁴ sub-boxes, hull of the results); with ``prune`` = an :class:`ErrorSet`, sub-boxes
on which V > c⁺ is proven are skipped (they hold no point of E(c⁺)).

**S4 (A4, actuator feasibility, :func:`actuator_feasible`).** True for a y-box only if, for every
y in it and every ξ ∈ E(c⁺) (the pruned sub-boxes of E's bounding box), z = Z(y, ξ) satisfies the state rows
z3 ∈ [min_speed, max_speed], |z4| ≤ max_accel, |z6| ≤ max_turn_rate and β(z) lies in the interior of
A(z) = {envelope_row(z, (c0·J, c1·T)) : |c| ≤ 1}: |a1| < J, |a2| < T, −ω < z6 + a2/g < ω and
acc_lo(z3) < z4 + a1/g < acc_hi(z3), acc_hi = min(A, (g/2)(v_max − z3)), acc_lo = max(−A, (g/2)(v_min − z3))
(``trailer_env.kernels.envelope_row``: then envelope_row(z, β) = β, so the env applies β unchanged).

**S5 (ZOH disturbance, §3.3, :func:`zoh_bound`).** Assume on [t_k, t_k + h] the held input is
a_k = β(z(t_k)) (the tail: A4 makes the envelope leave β unchanged), y(t_k) is in the cell and ξ(t) ∈ E(c⁺).
Let d(t) = a_k − β(z(t)), so w = M·d. Along the flat system, ż = (z3w, z4, a1, z6, a2): dβ/dt is affine in
the held input, dβ/dt(z, a) = F(z) + G(z)·(a − β(z)), where F(z) = dβ/dt along the continuous closed loop
(a = β: y⃛ = y⃛*, ë = −k1ė − k0e) and G = [∂β/∂z4, ∂β/∂z6]:

    dy⃛*/dt = ∂³Ψ[ẏ, ẏ, ẏ] + 3HΨ[ẏ, ÿ] + JΨ·y⃛* + (k1² − k0)·ė + k1k0·e,
    F1 = z6·(w⊥·y⃛*) + w·dy⃛*/dt + z4z6² + 2z3z6·β2,
    F2 = (z6·(−w·y⃛*) + w⊥·dy⃛*/dt − 2β1z6 − 2z4β2 − β2z4)/z3,
    G = [[w·JΨw − k1, z3·(w·JΨw⊥) + 2z3z6], [(w⊥·JΨw − 2z6)/z3, w⊥·JΨw⊥ − k1 − 2z4/z3]].

So d' = −F − G·d, d(t_k) = d0 (|d0| ≤ ``beta_error``, the float error of the applied β; 0 by default),
and with F̄ ≥ |F|, Ḡ ≥ |G| (entrywise, over the region) a scalar Grönwall bound
U⁰ = (|d0|∞ + h·max F̄)·e^{h·‖Ḡ‖∞} on max_i sup|d_i| is refined by U ← |d0| + h(F̄ + Ḡ·U) (each iterate is
again a sup bound over [t_k, t_k + h], since |d_i(τ)| ≤ |d0_i| + ∫(F̄_i + Σ_j Ḡ_ij|d_j|)). Then
sup|w| ≤ W_cell = √(U1² + sup z3²·U2²). The region: y ranges over the cell inflated by ρ with h·S < ρ,
S ≥ sup|ẏ| = sup|Ψ + e| over the inflated box × E(c⁺) (checked: then y(t) cannot leave it within h), and
ξ over E(c⁺). With ``held="box"`` the held input is instead any a ∈ [−J, J]×[−T, T] (no A4): then
|d(τ)| ≤ |d0| + τ·sup|F + G·(a − β)| directly.

**S5' (structured ZOH bound, the default of :func:`zoh_bound`; :func:`zoh_terms`).** Same assumptions as S5
(held a_k on [t_k, t_k + h], y(t) in the a-priori box, ξ(t) ∈ E(c⁺): first exit, S2). With y⃛ = M(z)a_k + n(z)
and M·β + n = y⃛*, w = y⃛ − y⃛* exactly, ë = −k1ė − k0e + w (exact), and differentiating (β) along the held
motion (ȧ = 0, ż3 = z4, ż4 = a1, ż5 = z6, ż6 = a2):

    dw/dt = D' − ℓ(ξ) + k1·w,   ℓ(ξ) = (k1² − k0)·ė + k1k0·e,
    D' = y⁗ − ∂³Ψ[ẏ, ẏ, ẏ] − 3HΨ[ẏ, ÿ] − JΨ·y⃛,                                           (S5')

with, in the heading frame (complex, ẏ = z3e^{iθ}): y⃛ = Y3e^{iθ}, Y3 = (a1 − z3z6²) + i(2z4z6 + z3a2),
y⁗ = (Ẏ3 + iz6Y3)e^{iθ}, Ẏ3 = (−z4z6² − 2z3z6a2) + i(2a1z6 + 3z4a2). (The brief's form
dw/dt = D − ℓ + (k1I − JΨ)w with D = y⁗ − ∂³Ψ[ẏ³] − 3HΨ[ẏ, ÿ] − JΨ·y⃛* is the same identity, D = D' + JΨw;
D' needs no bound on ‖JΨ‖, the Lipschitz constant is k1 exactly.) Grönwall: |w(t)| ≤ |w0|e^{k1t} +
(D̄ + S_ℓ)(e^{k1t} − 1)/k1, where S_ℓ = sup_{E(c⁺)} |ℓ| = √(c⁺·gᵀP⁻¹g), g = (k1k0, k1² − k0), is EXACT
(support function of the ellipsoid, Fractions then a square root rounded up; :func:`ell_feedback_sup`) and
D̄ ≥ sup|D'| is enclosed with intervals over z(t) ∈ Z(inflated box × E(c⁺) sub-boxes) and
a_k ∈ β(cell × E(c⁺)) (+ ``beta_error``), using z6 − w⊥·JΨw = (w⊥·ė)/z3 (exact, from ÿ = JΨẏ + ė).
Second form (valid by continuity): while |w| ≤ W̃ (W̃ = W_max by default), Y3 = frame(y⃛*(z(t))) + frame(w)
with |w| ≤ W̃, and a1 = R3 + z3z6², z3a2 = I3 − 2z4z6 remove a_k from Ẏ3; if the resulting W < W̃ then
|w| ≤ W on the whole period (let t* be the first time |w| > W̃: on [t_k, t*] |w| ≤ W < W̃, so t* does not
exist). ``W`` is the smaller of the two valid bounds. Measured looseness: the interval D̄
is 2–15× the float sup|D'| (e.g. harbor-like Loiter at v = 2, r = 0.1: float sup|D'| ≈ 0.30 m/s³, interval
median ≈ 2–4), so most cells of harbor do not close; see the report of task H2b.

**S6 (the sampled loop, what the certificate uses; :class:`SampledErrorSet`, :func:`sampled_zoh_bound`).**
S5' treats the stale part of the held input as a disturbance of the continuous loop; most of its bound is the
stale feedback S_ℓ, which is not a disturbance at all but the exact linear effect of holding the feedback. S6
keeps it exact. Assume on [t_k, t_k + h] the held input is a_k = β(z(t_k)) (A4), so y⃛(t_k) = y⃛*(z(t_k)). With
Ψ₂ = HΨ[ẏ, ẏ] + JΨ·ÿ (ë = y⃛ − Ψ₂, S1) and dΨ₂/dt = ∂³Ψ[ẏ³] + 3HΨ[ẏ, ÿ] + JΨ·y⃛, for s ∈ [0, h]

    ë(t_k + s) = −k1·ė_k − k0·e_k + δ(s),   δ(s) = ∫₀ˢ D'(t_k + σ) dσ   (D' of S5', exact),

    ξ(t_k + s) = (F(s) ⊗ I₂)·ξ_k + d(s),   F(s) = [[1 − k0s²/2, s − k1s²/2], [−k0s, 1 − k1s]],
    d(s) = (∫₀ˢ (s − σ)δ(σ)dσ, ∫₀ˢ δ(σ)dσ),   so |D'| ≤ D̄ gives |d_e| ≤ D̄s³/6, |d_ė| ≤ D̄s²/2 and
    ‖d(s)‖_P ≤ D̄·N,  N² = P11(h³/6)² + 2|P12|(h³/6)(h²/2) + P22(h²/2)²   (increasing in s).

Proved exactly (Fractions) for the P of (L): ‖F(h)‖_P ≤ ρ̄ < 1 (ρ̄²P − F(h)ᵀPF(h) ⪰ 0) and ‖F(s)‖_P ≤ 1 for
s ∈ [0, h] (P − F(s)ᵀPF(s) = s·G(s) by (L), G(s) ⪰ 0 on 64 pieces of [0, h] in rational interval arithmetic).
Let c = c_i/(2 − ρ̄)² with c_i = r²/(P⁻¹)₁₁ (the region E(c_i) has e-radius r, the map's ``error_radius``),
and D_max with N·D_max ≤ (1 − ρ̄)√c. **Statement: if ξ(t_k) ∈ E(c), y(t_k) is in a cell whose D̄ (an enclosure
of |D'| over the cell inflated by the a-priori ρ, every ξ ∈ E(c_i⁺) and the held a_k ∈ β(cell × E(c_i⁺))) is
≤ D_max, then ξ(t) ∈ E(c_i) on [t_k, t_k + h] and ξ(t_k + h) ∈ E(c).** Proof: let t* be the first time in the
period at which ξ leaves E(c_i⁺) or y the inflated cell (none: t* = t_k + h). On [t_k, t*], |D'| ≤ D̄, so
‖ξ(t)‖_P ≤ ‖ξ_k‖_P + D̄N ≤ √c + (1 − ρ̄)√c = √c_i < √c_i⁺ and y moves less than ρ (S5); by continuity
t* = t_k + h, and ‖ξ(t_k + h)‖_P ≤ ρ̄√c + (1 − ρ̄)√c = √c. ∎ (The same holds from any ξ_k ∈ E(c′) with
c ≤ c′ ≤ c(1 + 2⁻²¹), which covers float rounding of the end test.) By induction over the periods, while y
stays in R (A7, driven by |e| ≤ r at every time): ξ ∈ E(c) at every sample and ξ ∈ E(c_i) always. The
budget D_max is linear in r and ~1/h: 6.9·r m/s³ at h = 0.1 s and gains (2, 1), against the ≈ 2.7·r left by
S5' after the stale-feedback term (measured on the built-in maps: ``benchmarks/bench_proof.py``).

**S6-R (rotation-equivariant fields, :func:`radial_zoh_bound`).** Same statement as S6, with D̄ of a cell taken from
its range of radii [r_lo, r_hi] about the field's rotation centre c (:meth:`~followset.fields.VectorField.
rotation_center`; Loiter and ConstantSpeed of a Loiter): if Ψ(c + Rp) = RΨ(c + p) for every rotation R, rotating a
held period about c gives a held period with the same held input (a is in the heading frame) and |D'| unchanged,
and E(c⁺) is rotation invariant, so the sup of |D'| over the cell's period region is at most the sup over the
radial segment at angle 0, for the radii [r_lo − ρ_r, r_hi + ρ_r] (ρ_r > h·sup|d|y − c|/dt|, the radial speed
only), the held inputs of the segment [r_lo, r_hi], and ξ ∈ E(c_i⁺). Proof: the first-exit argument of S6 with
"y leaves the inflated cell" replaced by "|y − c| leaves [r_lo − ρ_r, r_hi + ρ_r]", at each instant applied to
the motion rotated so that y(t) is at angle 0. The tangential extent of the cell and the tangential motion over
the period cost nothing: on harbor's and paper's 9 m loiters at 1 m/s the bound is ~2.4× smaller than the box
route's (every cell of the cycle passes at r = 0.03 m/s, 5 % of them by the box route).

The certificate keeps a cell in the robust set R only if :func:`actuator_feasible` (over the region E(c_i⁺),
which holds E(c)) and D̄ ≤ D_max (:func:`sampled_zoh_bound`, S6, or :func:`radial_zoh_bound`, S6-R, the smaller). Not covered here: the RK4 and float error of
the env (A2, its ε_RK; the applied β's float error enters as ``beta_error``, 0 by default); R's invariance (A7).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import re
from fractions import Fraction

import numpy as np

from . import interval as ia
from .enclosure import unit_vector_range
from .interval.rounding import down, up, widen_up

__all__ = ["Ellipsoid", "EllipsoidError", "design_ellipsoid", "check_ellipsoid", "ErrorSet", "error_set",
           "flat_box", "beta_box", "actuator_feasible", "zoh_bound", "zoh_terms", "ell_feedback_sup", "E_MARGIN",
           "FORMAT", "SampledErrorSet", "sampled_error_set", "sampled_matrix", "sampled_zoh_bound", "SAMPLED_FORMAT",
           "radial_zoh_bound", "cell_radii", "RADIAL_PIECE", "RADIAL_REFINE"]

log = logging.getLogger(__name__)

#: manifest format of :meth:`ErrorSet.to_dict`
FORMAT = "followset.error_set/1"
#: relative level margin: enclosures are taken over E(c⁺), c⁺ = c·(1 + E_MARGIN) (S2's continuity argument)
E_MARGIN = Fraction(1, 2**20)
#: limits of the rational strings read by :meth:`ErrorSet.from_dict` (digits of numerator / denominator)
_MAX_DIGITS = 400
_RATIONAL = re.compile(r"^-?[0-9]{1,%d}(/[0-9]{1,%d})?$" % (_MAX_DIGITS, _MAX_DIGITS))
#: largest number of (y × error) sub-boxes evaluated in one batch (memory: ~150 intervals of this size)
_CHUNK = 1 << 15


class EllipsoidError(ValueError):
    """An :class:`Ellipsoid` or :class:`ErrorSet` fails its exact check (the message names the condition)."""


# ============================================================================ exact rationals
def _frac(name: str, x) -> Fraction:
    """A finite real number as an exact Fraction (floats converted exactly); errors name the parameter."""
    if isinstance(x, Fraction):
        return x
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise ValueError(f"parameter {name!r} must be a real number, got {x!r}")
    if not math.isfinite(float(x)):
        raise ValueError(f"parameter {name!r} must be finite, got {x!r}")
    return Fraction(x) if isinstance(x, (int, np.integer)) else Fraction(float(x))


def _sqrt_up(x: Fraction) -> float:
    """The smallest float g found with g ≥ 0 and g² ≥ x (exact comparison): an upper bound of √x. Domain x ≥ 0."""
    if x < 0:
        raise ValueError(f"_sqrt_up: argument must be >= 0, got {x}")
    g = math.sqrt(float(x))
    while Fraction(g) ** 2 < x:
        g = math.nextafter(g, math.inf)
    while g > 0 and Fraction(math.nextafter(g, 0.0)) ** 2 >= x:
        g = math.nextafter(g, 0.0)
    return g


def _sqrt_down(x: Fraction) -> float:
    """The largest float g found with g ≥ 0 and g² ≤ x (exact comparison): a lower bound of √x. Domain x ≥ 0."""
    if x < 0:
        raise ValueError(f"_sqrt_down: argument must be >= 0, got {x}")
    g = math.sqrt(float(x))
    while g > 0 and Fraction(g) ** 2 > x:
        g = math.nextafter(g, 0.0)
    while Fraction(math.nextafter(g, math.inf)) ** 2 <= x:
        g = math.nextafter(g, math.inf)
    return g


def _float_up(x: Fraction) -> float:
    """Smallest float ≥ x."""
    f = float(x)
    return f if Fraction(f) >= x else math.nextafter(f, math.inf)


def _float_down(x: Fraction) -> float:
    """Largest float ≤ x."""
    f = float(x)
    return f if Fraction(f) <= x else math.nextafter(f, -math.inf)


def _solve3(A, b):
    """Exact solution of the 3×3 linear system A·x = b (Fractions, Gaussian elimination with pivot search)."""
    M = [list(row) + [bi] for row, bi in zip(A, b)]
    n = 3
    for col in range(n):
        piv = next((r for r in range(col, n) if M[r][col] != 0), None)
        if piv is None:
            raise EllipsoidError("Lyapunov equation (L) is singular for these gains and alpha "
                                 "(A_c + alpha/2·I has eigenvalues summing to zero)")
        M[col], M[piv] = M[piv], M[col]
        for r in range(n):
            if r != col and M[r][col] != 0:
                f = M[r][col] / M[col][col]
                M[r] = [x - f * y for x, y in zip(M[r], M[col])]
    return [M[i][n] / M[i][i] for i in range(n)]


def _lyapunov(k1: Fraction, k0: Fraction, alpha: Fraction, q1: Fraction, q2: Fraction):
    """(P11, P12, P22) solving (L) exactly: with a = α/2, d = a − k1, A = [[a, 1], [−k0, d]],
    entries (1,1), (1,2), (2,2) of AᵀP + PA = −Q: 2aP11 − 2k0P12 = −q1, P11 + (a + d)P12 − k0P22 = 0,
    2P12 + 2dP22 = −q2."""
    a = alpha / 2
    d = a - k1
    return tuple(_solve3([[2 * a, -2 * k0, 0], [1, a + d, -k0], [0, 2, 2 * d]], [-q1, 0, -q2]))


# ============================================================================ S2: the ellipsoid
@dataclasses.dataclass(frozen=True)
class Ellipsoid:
    """V(ξ) = ξᵀ(P⊗I₂)ξ for the gains (k1, k0): exact rationals α, Q = diag(q), P = (P11, P12, P22) and κ
    (module docstring, S2). Build with :func:`design_ellipsoid`; :func:`check_ellipsoid` re-proves it."""

    k1: Fraction                      # [1/s]   damping gain
    k0: Fraction                      # [1/s²]  stiffness gain
    alpha: Fraction                   # [1/s]   decay rate of (L)
    q: tuple[Fraction, Fraction]      # Q = diag(q1, q2)
    P: tuple[Fraction, Fraction, Fraction]   # (P11, P12, P22)
    kappa: Fraction                   # [s⁴/m²·...] c = κ·W² makes E(c) invariant for |w| ≤ W

    @property
    def det(self) -> Fraction:
        """det P (exact)."""
        P11, P12, P22 = self.P
        return P11 * P22 - P12 * P12

    @property
    def Pinv11(self) -> Fraction:
        """(P⁻¹)₁₁ = P22/det P (exact)."""
        return self.P[2] / self.det

    @property
    def Pinv22(self) -> Fraction:
        """(P⁻¹)₂₂ = P11/det P (exact)."""
        return self.P[0] / self.det

    @property
    def gamma_e_sq(self) -> Fraction:
        """γ_e² = κ·(P⁻¹)₁₁ (exact): |e| ≤ γ_e·W over E(κW²)."""
        return self.kappa * self.Pinv11

    @property
    def gamma_ed_sq(self) -> Fraction:
        """γ_ė² = κ·(P⁻¹)₂₂ (exact): |ė| ≤ γ_ė·W over E(κW²)."""
        return self.kappa * self.Pinv22

    @property
    def gamma_e(self) -> float:
        """γ_e rounded up (a float ≥ √(κ(P⁻¹)₁₁), by exact comparison)."""
        return _sqrt_up(self.gamma_e_sq)

    @property
    def gamma_ed(self) -> float:
        """γ_ė rounded up."""
        return _sqrt_up(self.gamma_ed_sq)


def _gamma_e_sq_float(k1, k0, alpha, q2):
    """γ_e² in floats for the grid search of :func:`design_ellipsoid` (nan where (L) has no P ≻ 0)."""
    a = alpha / 2
    d = a - k1
    A = np.array([[2 * a, -2 * k0, 0], [1, a + d, -k0], [0, 2, 2 * d]], float)
    try:
        P11, P12, P22 = np.linalg.solve(A, [-1.0, 0.0, -q2])
    except np.linalg.LinAlgError:
        return math.nan
    det = P11 * P22 - P12 * P12
    if not (P11 > 0 and det > 0):
        return math.nan
    kappa = (P12 * P12 + P22 * P22 / q2) / alpha
    return kappa * P22 / det


def design_ellipsoid(k1: float = 2.0, k0: float = 1.0) -> Ellipsoid:
    """The ellipsoid minimizing γ_e over a grid of α and Q = diag(1, q), snapped to simple rationals.

    Domain: k1, k0 finite > 0 (Hurwitz A_c). A float grid search (α ∈ (0, 2σ), σ = A_c's decay rate;
    q ∈ [0.01, 100] log-spaced) then an exact local search over α = j/100 and q snapped to denominators ≤ 20;
    P solves (L) exactly in Fractions and κ = pᵀQ⁻¹p/α. For k1 = 2, k0 = 1: α ≈ 0.3, q ≈ 8, γ_e ≈ 1.389.
    """
    K1, K0 = _frac("k1", k1), _frac("k0", k0)
    if K1 <= 0 or K0 <= 0:
        raise ValueError(f"design_ellipsoid: gains must be > 0 (Hurwitz), got k1={k1!r}, k0={k0!r}")
    return _design(K1, K0)


@functools.lru_cache(maxsize=16)
def _design(K1: Fraction, K0: Fraction) -> Ellipsoid:
    """:func:`design_ellipsoid` for checked exact gains; cached (deterministic, and the result is frozen):
    a certificate's load, map match and verification each ask for the same one."""
    f1, f0 = float(K1), float(K0)
    disc = f1 * f1 - 4 * f0
    sigma = (f1 - math.sqrt(disc)) / 2 if disc >= 0 else f1 / 2        # min −Re λ(A_c)
    best = (math.inf, None)
    for alpha in np.linspace(0.02, 1.98, 50) * sigma:
        for q in np.logspace(-2, 2, 81):
            g = _gamma_e_sq_float(f1, f0, alpha, q)
            if g < best[0]:
                best = (g, (alpha, q))
    if best[1] is None:
        raise EllipsoidError(f"design_ellipsoid: no alpha, q gives P > 0 "
                             f"for k1={float(K1)!r}, k0={float(K0)!r}")
    a0, q0 = best[1]
    ex_best = None
    for j in range(-6, 7):
        alpha = Fraction(round(a0 * 100) + j, 100)
        if alpha <= 0 or float(alpha) >= 2 * sigma:
            continue
        for m in np.linspace(0.85, 1.15, 13):
            q = Fraction(q0 * m).limit_denominator(20)
            if q <= 0:
                continue
            try:
                ell = _build(K1, K0, alpha, (Fraction(1), q))
            except EllipsoidError:
                continue
            if ex_best is None or ell.gamma_e_sq < ex_best.gamma_e_sq:
                ex_best = ell
    if ex_best is None:
        raise EllipsoidError(f"design_ellipsoid: the exact search found no P > 0 "
                             f"for k1={float(K1)!r}, k0={float(K0)!r}")
    log.debug("design_ellipsoid(k1=%s, k0=%s): alpha %s, q %s, gamma_e %.4f, gamma_ed %.4f", float(K1), float(K0),
              ex_best.alpha, ex_best.q[1], ex_best.gamma_e, ex_best.gamma_ed)
    return check_ellipsoid(ex_best, K1, K0)


def _build(k1: Fraction, k0: Fraction, alpha: Fraction, q: tuple[Fraction, Fraction]) -> Ellipsoid:
    P = _lyapunov(k1, k0, alpha, *q)
    if not (P[0] > 0 and P[0] * P[2] - P[1] ** 2 > 0):
        raise EllipsoidError("P not positive definite")
    kappa = (P[1] ** 2 / q[0] + P[2] ** 2 / q[1]) / alpha
    return Ellipsoid(k1, k0, alpha, q, P, kappa)


def check_ellipsoid(ell: Ellipsoid, k1: float, k0: float) -> Ellipsoid:
    """Re-prove S2 for ``ell`` from scratch, exactly (Fractions): the gains are (k1, k0) (converted exactly),
    every entry is a Fraction, α > 0, Q ≻ 0, P ≻ 0, (L) holds with equality, κ·α ≥ pᵀQ⁻¹p.
    Returns ``ell``; raises :class:`EllipsoidError` naming the first condition that fails."""
    if not isinstance(ell, Ellipsoid):
        raise EllipsoidError(f"check_ellipsoid: expected an Ellipsoid, got {type(ell).__name__}")
    vals = {"k1": ell.k1, "k0": ell.k0, "alpha": ell.alpha, "q1": ell.q[0], "q2": ell.q[1],
            "P11": ell.P[0], "P12": ell.P[1], "P22": ell.P[2], "kappa": ell.kappa}
    for name, v in vals.items():
        if not isinstance(v, Fraction):
            raise EllipsoidError(f"ellipsoid: {name} must be an exact Fraction, got {type(v).__name__} {v!r}")
    if ell.k1 != _frac("k1", k1) or ell.k0 != _frac("k0", k0):
        raise EllipsoidError(f"ellipsoid: made for gains k1={ell.k1}, k0={ell.k0}, checked against k1={k1!r}, "
                             f"k0={k0!r}")
    if ell.k1 <= 0 or ell.k0 <= 0:
        raise EllipsoidError(f"ellipsoid: gains must be > 0, got k1={ell.k1}, k0={ell.k0}")
    if ell.alpha <= 0:
        raise EllipsoidError(f"ellipsoid: alpha must be > 0, got {ell.alpha}")
    q1, q2 = ell.q
    if not (q1 > 0 and q2 > 0):
        raise EllipsoidError(f"ellipsoid: Q = diag({q1}, {q2}) is not positive definite")
    P11, P12, P22 = ell.P
    if not (P11 > 0 and P11 * P22 - P12 * P12 > 0):
        raise EllipsoidError(f"ellipsoid: P = [[{P11}, {P12}], [{P12}, {P22}]] is not positive definite")
    # (L): A = A_c + α/2·I = [[a, 1], [−k0, a − k1]]; R = AᵀP + PA + Q must vanish exactly
    a = ell.alpha / 2
    A = ((a, Fraction(1)), (-ell.k0, a - ell.k1))
    P = ((P11, P12), (P12, P22))
    Q = ((q1, Fraction(0)), (Fraction(0), q2))
    for i in range(2):
        for j in range(2):
            r = sum(A[k][i] * P[k][j] + P[i][k] * A[k][j] for k in range(2)) + Q[i][j]
            if r != 0:
                raise EllipsoidError(f"ellipsoid: the Lyapunov identity (L) fails at entry ({i + 1}, {j + 1}): "
                                     f"residual {r}")
    need = P12 * P12 / q1 + P22 * P22 / q2            # pᵀQ⁻¹p, p = P·(0, 1) = (P12, P22)
    if ell.kappa * ell.alpha < need:
        raise EllipsoidError(f"ellipsoid: kappa = {ell.kappa} < p'Q^-1 p / alpha = {need / ell.alpha} "
                             f"(S-procedure condition)")
    return ell


# ============================================================================ the error set
def _rat_str(x: Fraction) -> str:
    return f"{x.numerator}/{x.denominator}"


def _rat_parse(where: str, s) -> Fraction:
    if not isinstance(s, str) or not _RATIONAL.match(s):
        raise EllipsoidError(f"{where}: expected a rational 'p/q' string, got {str(s)[:80]!r}")
    x = Fraction(s)
    return x


@dataclasses.dataclass(frozen=True)
class ErrorSet:
    """E = E(c) = {ξ : ξᵀ(P⊗I₂)ξ ≤ c} with |e| ≤ r on E (S2). Build with :func:`error_set`.

    Exact: ``ellipsoid``, ``r`` [m/s], ``c`` = r²/(P⁻¹)₁₁. Rigorous floats: ``W_max`` [m/s²] (rounded down,
    κ·W_max² ≤ c exactly: E is invariant while |w| ≤ W_max), ``e_max`` = r (max |e| on E, exact),
    ``ed_max`` [m/s²] ≥ sup |ė| on E, ``e_box`` / ``ed_box`` ≥ the e / ė radius of E(c⁺) (the bounding box
    every enclosure uses). Nearest floats for the shield's float end test ξᵀ(P⊗I)ξ ≤ c: ``P11``, ``P12``,
    ``P22``, ``c_float``.
    """

    ellipsoid: Ellipsoid
    r: Fraction
    c: Fraction
    W_max: float
    e_max: float
    ed_max: float
    e_box: float
    ed_box: float
    P11: float
    P12: float
    P22: float
    c_float: float

    @property
    def c_plus(self) -> Fraction:
        """c⁺ = c·(1 + :data:`E_MARGIN`): the level over which enclosures are taken (S2)."""
        return self.c * (1 + E_MARGIN)

    def V(self, e, ed) -> np.ndarray:
        """ξᵀ(P⊗I₂)ξ in floats (not rigorous) for e, ė of shape (..., 2)."""
        e = np.asarray(e, float)
        ed = np.asarray(ed, float)
        return (self.P11 * np.sum(e * e, -1) + 2 * self.P12 * np.sum(e * ed, -1)
                + self.P22 * np.sum(ed * ed, -1))

    def contains(self, e, ed) -> np.ndarray:
        """ξ ∈ E in floats (not rigorous; for the shield's end test and tests): e, ė (..., 2) → bool (...)."""
        return self.V(e, ed) <= self.c_float

    def to_dict(self) -> dict:
        """JSON-safe dict: exact rationals as 'p/q' strings, floats as floats (:meth:`from_dict` re-proves it)."""
        el = self.ellipsoid
        return {"format": FORMAT, "k1": _rat_str(el.k1), "k0": _rat_str(el.k0), "alpha": _rat_str(el.alpha),
                "Q": [_rat_str(x) for x in el.q], "P": [_rat_str(x) for x in el.P], "kappa": _rat_str(el.kappa),
                "r": _rat_str(self.r), "c": _rat_str(self.c), "W_max": self.W_max, "e_max": self.e_max,
                "ed_max": self.ed_max, "e_box": self.e_box, "ed_box": self.ed_box, "P11": self.P11,
                "P12": self.P12, "P22": self.P22, "c_float": self.c_float}

    @classmethod
    def from_dict(cls, d, where: str = "error_set") -> "ErrorSet":
        """Inverse of :meth:`to_dict`, strict: exactly the keys of :meth:`to_dict`, the ellipsoid re-checked
        (:func:`check_ellipsoid`) and every derived value recomputed and compared for equality."""
        keys = {"format", "k1", "k0", "alpha", "Q", "P", "kappa", "r", "c", "W_max", "e_max", "ed_max",
                "e_box", "ed_box", "P11", "P12", "P22", "c_float"}
        ell = _parse_manifest(d, where, keys, FORMAT)
        r = _positive_float_rational(where, "r", d["r"])
        return _matches_recomputed(d, where, keys, error_set(ell, float(r)))


def _parse_manifest(d, where: str, keys: set, fmt: str) -> Ellipsoid:
    """The strict part shared by :meth:`ErrorSet.from_dict` and :meth:`SampledErrorSet.from_dict`: ``d`` a mapping
    with exactly ``keys``, format ``fmt``, Q / P lists of 2 / 3 rationals; returns the ellipsoid, re-checked."""
    if not isinstance(d, dict):
        raise EllipsoidError(f"{where}: expected a mapping, got {type(d).__name__}")
    if set(d) != keys:
        raise EllipsoidError(f"{where}: keys {sorted(map(str, d))} differ from {sorted(keys)} "
                             f"(missing {sorted(keys - set(d))}, unknown {sorted(map(str, set(d) - keys))})")
    if d["format"] != fmt:
        raise EllipsoidError(f"{where}: format {str(d['format'])[:80]!r}, expected {fmt!r}")
    for k in ("Q", "P"):
        n = 2 if k == "Q" else 3
        if not isinstance(d[k], list) or len(d[k]) != n:
            raise EllipsoidError(f"{where}: {k} must be a list of {n} rationals, got {str(d[k])[:80]}")
    ell = Ellipsoid(_rat_parse(f"{where}: k1", d["k1"]), _rat_parse(f"{where}: k0", d["k0"]),
                    _rat_parse(f"{where}: alpha", d["alpha"]),
                    tuple(_rat_parse(f"{where}: Q[{i}]", x) for i, x in enumerate(d["Q"])),
                    tuple(_rat_parse(f"{where}: P[{i}]", x) for i, x in enumerate(d["P"])),
                    _rat_parse(f"{where}: kappa", d["kappa"]))
    return check_ellipsoid(ell, ell.k1, ell.k0)


def _positive_float_rational(where: str, name: str, s) -> Fraction:
    """A manifest rational that must be > 0 and exactly a float value (the parameters the sets are built from)."""
    x = _rat_parse(f"{where}: {name}", s)
    if x <= 0 or Fraction(float(x)) != x:
        raise EllipsoidError(f"{where}: {name} must be a positive float value, got {x}")
    return x


def _matches_recomputed(d, where: str, keys: set, out):
    """``out`` if every entry of ``d`` equals ``out.to_dict()``'s (numbers typed as numbers), else EllipsoidError."""
    ref = out.to_dict()
    for k in sorted(keys):
        v = d[k]
        if isinstance(ref[k], float) and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise EllipsoidError(f"{where}: {k} must be a number, got {str(v)[:80]!r}")
        if v != ref[k]:
            raise EllipsoidError(f"{where}: {k} = {str(v)[:80]} does not match the recomputed {ref[k]}")
    return out


def error_set(ell: Ellipsoid, r: float) -> ErrorSet:
    """E with e-radius r [m/s] (finite > 0): c = r²·(P⁻¹)₁₁⁻¹, W_max = √(c/κ) rounded down, ed_max = √(c(P⁻¹)₂₂)
    rounded up, e_box / ed_box the radii of E(c⁺) rounded up. ``ell`` must pass :func:`check_ellipsoid`."""
    check_ellipsoid(ell, ell.k1, ell.k0)
    R = _frac("r", r)
    if R <= 0:
        raise ValueError(f"error_set: parameter 'r' must be > 0, got {r!r}")
    c = R * R / ell.Pinv11
    W = _sqrt_down(c / ell.kappa)
    if ell.kappa * Fraction(W) ** 2 > c:        # exact re-check of the invariance condition c ≥ κ·W_max²
        raise EllipsoidError(f"error_set: W_max = {W} violates c >= kappa·W_max^2")
    cp = c * (1 + E_MARGIN)
    return ErrorSet(ell, R, c, W, _float_up(R), _sqrt_up(c * ell.Pinv22), _sqrt_up(cp * ell.Pinv11),
                    _sqrt_up(cp * ell.Pinv22), float(ell.P[0]), float(ell.P[1]), float(ell.P[2]), float(c))


# ============================================================================ interval helpers
def _I(x) -> ia.Interval:
    return x if isinstance(x, ia.Interval) else ia.Interval(x)


def _meet(a: ia.Interval, b: ia.Interval) -> ia.Interval:
    """a ∩ b for two enclosures of one real quantity (never empty for sound inputs; NaN bounds are dropped)."""
    lo = np.fmax(a.lo, b.lo)
    hi = np.fmin(a.hi, b.hi)
    if np.any(lo > hi):
        raise ArithmeticError("error_set: disjoint enclosures of one quantity (unsound input)")
    return ia.Interval(lo, hi)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1]


def _det(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _mv(J, v):
    """J·v, J row-major (4,)."""
    return J[0] * v[0] + J[1] * v[1], J[2] * v[0] + J[3] * v[1]


def _quad(H, u):
    """HΨ[u, u]_i = Σ_jk H_ijk u_j u_k (H at i·4 + j·2 + k; symmetric in j, k: H_i01 encloses H_i10)."""
    s0, s1, p = ia.sqr(u[0]), ia.sqr(u[1]), u[0] * u[1]
    return tuple(H[4 * i] * s0 + 2.0 * (H[4 * i + 1] * p) + H[4 * i + 3] * s1 for i in range(2))


def _bil(H, u, v):
    """HΨ[u, v]_i (symmetric in j, k)."""
    m = u[0] * v[1] + u[1] * v[0]
    return tuple(H[4 * i] * (u[0] * v[0]) + H[4 * i + 1] * m + H[4 * i + 3] * (u[1] * v[1]) for i in range(2))


def _cub(D, u):
    """∂³Ψ[u, u, u]_i (D at i·8 + j·4 + k·2 + l, fully symmetric)."""
    c0, c1 = ia.power(u[0], 3), ia.power(u[1], 3)
    s0, s1 = ia.sqr(u[0]), ia.sqr(u[1])
    return tuple(D[8 * i] * c0 + 3.0 * (D[8 * i + 1] * (s0 * u[1])) + 3.0 * (D[8 * i + 3] * (u[0] * s1))
                 + D[8 * i + 7] * c1 for i in range(2))


def _ymat(iv: ia.Interval) -> ia.Interval:
    """(N,) → (N, 1) for broadcasting against (N, S) error sub-boxes."""
    return ia.Interval(iv.lo[:, None], iv.hi[:, None])


def _pieces(lo, hi, s):
    """s pieces [t_k, t_{k+1}] covering [lo, hi] exactly (shared float endpoints; first lo, last hi): (N, s)."""
    t = [lo] + [lo + (hi - lo) * (k / s) for k in range(1, s)] + [hi]
    return np.stack(t[:-1], -1), np.stack(t[1:], -1)


def _error_subboxes(E, ED, splits):
    """The four error axes cut into ``splits`` pieces each: four (N, splits⁴) Intervals."""
    axes = [_pieces(np.asarray(x.lo, float), np.asarray(x.hi, float), splits) for x in (*E, *ED)]
    s = splits
    idx = np.indices((s, s, s, s)).reshape(4, -1)          # (4, S)
    out = []
    for k, (lo, hi) in enumerate(axes):
        out.append(ia.Interval(lo[:, idx[k]], hi[:, idx[k]]))
    return out


def _as_pair(name, v, n):
    """An error box component pair (two Intervals, or two radii) broadcast to (n,)."""
    if not (isinstance(v, (tuple, list)) and len(v) == 2):
        raise ValueError(f"parameter {name!r} must be a pair of Intervals (components 1 and 2), got {v!r}")
    out = []
    for x in v:
        x = _I(x) if isinstance(x, ia.Interval) else ia.Interval(-abs(float(x)), abs(float(x)))
        lo, hi = np.broadcast_to(x.lo, (n,)).astype(float), np.broadcast_to(x.hi, (n,)).astype(float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"parameter {name!r}: components must be finite intervals with lo <= hi")
        out.append(ia.Interval(lo.copy(), hi.copy()))
    return out


def _check_boxes(y1, y2):
    if not (isinstance(y1, ia.Interval) and isinstance(y2, ia.Interval)):
        raise ValueError("parameters 'y1', 'y2' must be Intervals (a batch of boxes)")
    y1 = ia.Interval(np.atleast_1d(y1.lo).astype(float), np.atleast_1d(y1.hi).astype(float))
    y2 = ia.Interval(np.atleast_1d(y2.lo).astype(float), np.atleast_1d(y2.hi).astype(float))
    if y1.shape != y2.shape or y1.lo.ndim != 1:
        raise ValueError(f"parameters 'y1', 'y2' must be 1-d Intervals of one shape, got {y1.shape}, {y2.shape}")
    for nm, y in (("y1", y1), ("y2", y2)):
        if not (np.all(np.isfinite(y.lo)) and np.all(np.isfinite(y.hi)) and np.all(y.lo <= y.hi)):
            raise ValueError(f"parameter {nm!r}: boxes must be finite with lo <= hi")
    return y1, y2


def _split_y(y1, y2, ys):
    """Each box cut into ys × ys sub-boxes: (N·ys²,) Intervals, box i's pieces at rows i·ys² … (i+1)·ys² − 1."""
    if ys == 1:
        return y1, y2
    l1, h1 = _pieces(y1.lo, y1.hi, ys)
    l2, h2 = _pieces(y2.lo, y2.hi, ys)
    i, j = np.indices((ys, ys)).reshape(2, -1)
    return (ia.Interval(l1[:, i].reshape(-1), h1[:, i].reshape(-1)),
            ia.Interval(l2[:, j].reshape(-1), h2[:, j].reshape(-1)))


def _check_splits(splits, name="splits"):
    if isinstance(splits, bool) or not isinstance(splits, (int, np.integer)) or not 1 <= splits <= 8:
        raise ValueError(f"parameter {name!r} must be an int in [1, 8], got {splits!r}")
    return int(splits)


def _gains(k1, k0):
    for nm, k in (("k1", k1), ("k0", k0)):
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not (math.isfinite(k) and k > 0):
            raise ValueError(f"parameter {nm!r} must be a finite number > 0, got {k!r}")
    return float(k1), float(k0)


def _field_terms(field, y1, y2, d3: bool):
    """Ψ (2), JΨ (4), HΨ (8) [and ∂³Ψ (16)] over the boxes, mean-value ∩ natural form, as (N, 1) Intervals."""
    out = [tuple(_ymat(x) for x in field.interval_centered(n, y1, y2)) for n in ("psi", "jacobian", "hessian")]
    if d3:   # natural form only: its mean-value form would need the 4th derivatives (slow to derive, small gain)
        out.append(tuple(_ymat(x) for x in field.interval("d3psi", y1, y2)))
    return out


def _core(terms, E, ED, k1, k0, dyn: bool):
    """Enclosures of z and β (S3) [and F, G of S5] over the (N, S) sub-boxes, given the field terms."""
    psi, J, H = terms[:3]
    yd = (psi[0] + E[0], psi[1] + E[1])                                  # ẏ = Ψ + e
    Jyd = _mv(J, yd)
    ydd = (Jyd[0] + ED[0], Jyd[1] + ED[1])                               # ÿ = JΨ·ẏ + ė
    n2 = ia.sqr(yd[0]) + ia.sqr(yd[1])
    z3 = ia.sqrt(n2)
    w = unit_vector_range(*yd)
    wp = (-w[1], w[0])
    z4 = _meet(_dot(w, ydd), _dot(yd, ydd) / z3)
    z6 = _meet(_dot(wp, ydd) / z3, _det(yd, ydd) / n2)
    hq = _quad(H, yd)
    Jydd = _mv(J, ydd)
    ys = tuple(hq[i] + Jydd[i] - k1 * ED[i] - k0 * E[i] for i in range(2))    # y⃛*, eq. (β)
    z3z6sq = z3 * ia.sqr(z6)
    a1 = _meet(_dot(w, ys) + z3z6sq, _dot(yd, ys) / z3 + z3z6sq)
    zz = 2.0 * (z4 * z6)
    a2 = _meet((_dot(wp, ys) - zz) / z3, (_det(yd, ys) / z3 - zz) / z3)
    out = dict(z3=z3, z4=z4, z6=z6, cos=w[0], sin=w[1], a1=a1, a2=a2, yd=yd, ydd=ydd, ed=ED, ys=ys)
    if not dyn:
        return out
    D3 = terms[3]
    kk = ia.Interval(k1) * k1 - k0                                        # k1² − k0 (rounded outward)
    kp = ia.Interval(k1) * k0
    cub = _cub(D3, yd)
    hb = _bil(H, yd, ydd)
    Jys = _mv(J, ys)
    ysd = tuple(cub[i] + 3.0 * hb[i] + Jys[i] + kk * ED[i] + kp * E[i] for i in range(2))   # d y⃛*/dt (S5)
    wys, wpys = _dot(w, ys), _dot(wp, ys)
    wysd, wpysd = _dot(w, ysd), _dot(wp, ysd)
    F1 = z6 * wpys + wysd + z4 * ia.sqr(z6) + 2.0 * (z3 * (z6 * a2))
    F2 = ((wpysd - z6 * wys) - 2.0 * (a1 * z6) - 3.0 * (z4 * a2)) / z3
    Jw, Jwp = _mv(J, w), _mv(J, wp)
    G11 = _dot(w, Jw) - k1
    G12 = z3 * _dot(w, Jwp) + 2.0 * (z3 * z6)
    G21 = (_dot(wp, Jw) - 2.0 * z6) / z3
    G22 = _dot(wp, Jwp) - k1 - 2.0 * (z4 / z3)
    out.update(F1=F1, F2=F2, G11=G11, G12=G12, G21=G21, G22=G22)
    return out


def _keep(prune, E, ED):
    """(N, S) mask of sub-boxes that may meet E(c⁺) (all True without ``prune``)."""
    if prune is None:
        return np.ones(E[0].shape, bool)
    P11, P12, P22 = (ia.Interval(down(np.float64(x)), up(np.float64(x))) for x in prune.ellipsoid.P)
    V = (P11 * (ia.sqr(E[0]) + ia.sqr(E[1])) + 2.0 * (P12 * (E[0] * ED[0] + E[1] * ED[1]))
         + P22 * (ia.sqr(ED[0]) + ia.sqr(ED[1])))
    return ~(V.lo > _float_up(prune.c_plus))


def _hull(iv: ia.Interval, keep):
    """Hull over the kept sub-boxes (axis 1): (N,) Interval (empty rows give [inf, -inf])."""
    lo = np.where(keep, iv.lo, np.inf).min(axis=1)
    hi = np.where(keep, iv.hi, -np.inf).max(axis=1)
    return ia.Interval(lo, hi)


def _batches(n, S):
    step = max(1, _CHUNK // max(S, 1))
    for i in range(0, n, step):
        yield slice(i, min(n, i + step))


def _evaluate(field, y1, y2, E, ED, k1, k0, splits, prune, dyn, reduce):
    """Run :func:`_core` over chunks of boxes × error sub-boxes and ``reduce(out, keep)`` each chunk."""
    n = y1.shape[0]
    S = splits ** 4
    results = []
    for sl in _batches(n, S):
        terms = _field_terms(field, y1[sl], y2[sl], dyn)
        sub = _error_subboxes([E[0][sl], E[1][sl]], [ED[0][sl], ED[1][sl]], splits)
        Es, EDs = sub[:2], sub[2:]
        keep = _keep(prune, Es, EDs)
        with np.errstate(all="ignore"):
            out = _core(terms, Es, EDs, k1, k0, dyn)
        results.append(reduce(out, keep))
    return results


def _error_inputs(y1, y2, e_box, ed_box):
    y1, y2 = _check_boxes(y1, y2)
    n = y1.shape[0]
    return y1, y2, _as_pair("e_box", e_box, n), _as_pair("ed_box", ed_box, n)


def flat_box(field, y1, y2, e_box, ed_box, splits: int = 1, prune: ErrorSet | None = None):
    """Enclosures (S3) of z3, z4, z6, cos z5, sin z5 over y ∈ [y1] × [y2] (N boxes) and e ∈ e_box, ė ∈ ed_box.

    ``e_box``, ``ed_box``: pairs of Intervals (components 1, 2; shape (N,) or scalar) or pairs of radii r
    (meaning [−r, r]). ``splits`` ∈ [1, 8]: pieces per error axis; ``prune``: skip sub-boxes outside E(c⁺).
    Returns a dict of (N,) Intervals; rows where Ψ + e may vanish have unbounded z4, z6 (and w ⊂ [−1, 1]²).
    """
    y1, y2, E, ED = _error_inputs(y1, y2, e_box, ed_box)
    splits = _check_splits(splits)
    names = ("z3", "z4", "z6", "cos", "sin")
    parts = _evaluate(field, y1, y2, E, ED, 2.0, 1.0, splits, prune, False,
                      lambda out, keep: {k: _hull(out[k], keep) for k in names})
    return {k: ia.Interval(np.concatenate([p[k].lo for p in parts]), np.concatenate([p[k].hi for p in parts]))
            for k in names}


def beta_box(field, y1, y2, e_box, ed_box, k1: float = 2.0, k0: float = 1.0, splits: int = 1,
             prune: ErrorSet | None = None):
    """Enclosures (S3) of β = (a1, a2) (:func:`followset.controller.beta_row`'s formula) over the same set as
    :func:`flat_box`, for gains k1, k0 (finite > 0). Returns (a1, a2), (N,) Intervals (unbounded where
    z3 may be 0)."""
    y1, y2, E, ED = _error_inputs(y1, y2, e_box, ed_box)
    splits = _check_splits(splits)
    k1, k0 = _gains(k1, k0)
    parts = _evaluate(field, y1, y2, E, ED, k1, k0, splits, prune, False,
                      lambda out, keep: (_hull(out["a1"], keep), _hull(out["a2"], keep)))
    return tuple(ia.Interval(np.concatenate([p[i].lo for p in parts]), np.concatenate([p[i].hi for p in parts]))
                 for i in range(2))


# ============================================================================ S4: actuator feasibility
_ENVELOPE_FIELDS = ("min_speed", "max_speed", "max_accel", "max_turn_rate", "max_jerk", "max_turn_accel",
                    "envelope_gain")


def _envelope_values(envelope):
    vals = {}
    for k in _ENVELOPE_FIELDS:
        v = getattr(envelope, k, None)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"envelope: parameter {k!r} must be a finite number > 0, got {v!r}")
        vals[k] = float(v)
    if vals["min_speed"] >= vals["max_speed"]:
        raise ValueError(f"envelope: 'min_speed' ({vals['min_speed']}) must be < 'max_speed' ({vals['max_speed']})")
    return vals


def _gains_of(err: ErrorSet, envelope):
    """(k1, k0) of the error set; an envelope that carries tracking gains must agree."""
    k1, k0 = float(err.ellipsoid.k1), float(err.ellipsoid.k0)
    for nm, k in (("tracking_k1", k1), ("tracking_k0", k0)):
        v = getattr(envelope, nm, None)
        if v is not None and Fraction(float(v)) != Fraction(k):
            raise ValueError(f"envelope: {nm} = {v!r} differs from the error set's gain {k!r}")
    return k1, k0


def _err_box(err: ErrorSet, n):
    if not isinstance(err, ErrorSet):
        raise ValueError(f"parameter 'err' must be an ErrorSet, got {type(err).__name__}")
    e, ed = err.e_box, err.ed_box
    return ([ia.Interval(np.full(n, -e), np.full(n, e)) for _ in range(2)],
            [ia.Interval(np.full(n, -ed), np.full(n, ed)) for _ in range(2)])


def actuator_feasible(field, y1, y2, err: ErrorSet, envelope, splits: int = 2, y_splits: int = 1) -> np.ndarray:
    """A4 (S4): bool (N,), True only if for every y in box i and every ξ ∈ E(c⁺) the state rows hold and
    β(Z(y, ξ)) lies in the interior of A(z) (then ``envelope_row`` leaves β unchanged). ``envelope``: any
    object with min_speed, max_speed [m/s], max_accel [m/s²], max_turn_rate [rad/s], max_jerk [m/s³],
    max_turn_accel [rad/s²], envelope_gain [1/s] (finite > 0). ``splits``: pieces per error axis (sub-boxes
    checked one by one, each must pass); ``y_splits``: each y-box cut into y_splits² pieces, each must pass."""
    y1, y2 = _check_boxes(y1, y2)
    splits = _check_splits(splits)
    ys = _check_splits(y_splits, "y_splits")
    n0 = y1.shape[0]
    y1, y2 = _split_y(y1, y2, ys)
    env = _envelope_values(envelope)
    k1, k0 = _gains_of(err, envelope)
    E, ED = _err_box(err, y1.shape[0])
    g = env["envelope_gain"]
    kg = 0.5 * g

    def verdict(out, keep):
        z3, z4, z6, a1, a2 = (out[k] for k in ("z3", "z4", "z6", "a1", "a2"))
        ok = (z3.lo >= env["min_speed"]) & (z3.hi <= env["max_speed"])
        ok &= (z4.lo >= -env["max_accel"]) & (z4.hi <= env["max_accel"])
        ok &= (z6.lo >= -env["max_turn_rate"]) & (z6.hi <= env["max_turn_rate"])
        ok &= (a1.lo > -env["max_jerk"]) & (a1.hi < env["max_jerk"])
        ok &= (a2.lo > -env["max_turn_accel"]) & (a2.hi < env["max_turn_accel"])
        t = z6 + a2 / g
        ok &= (t.lo > -env["max_turn_rate"]) & (t.hi < env["max_turn_rate"])
        acc_hi = ia.minimum(env["max_accel"], kg * (env["max_speed"] - z3))
        acc_lo = ia.maximum(-env["max_accel"], kg * (env["min_speed"] - z3))
        s = z4 + a1 / g
        ok &= (s.lo > acc_lo.hi) & (s.hi < acc_hi.lo)
        ok &= np.isfinite(a1.lo) & np.isfinite(a1.hi) & np.isfinite(a2.lo) & np.isfinite(a2.hi)
        return np.all(ok | ~keep, axis=1) & np.any(keep, axis=1)

    with np.errstate(all="ignore"):
        parts = _evaluate(field, y1, y2, E, ED, k1, k0, splits, err, False, verdict)
    return np.concatenate(parts).reshape(n0, ys * ys).all(axis=1)


# ============================================================================ S5: the ZOH bound
def _inflate(y: ia.Interval, rho):
    return ia.Interval(down(y.lo - rho), up(y.hi + rho))


def _zoh_forward(field, y1, y2, err: ErrorSet, envelope, h: float, splits: int = 2, held: str = "beta",
                 beta_error: float = 0.0, y_splits: int = 1) -> np.ndarray:
    """W_cell (N,) [m/s²] (S5): a rigorous upper bound of sup |M(z(t))·(a_k − β(z(t)))| over t ∈ [t_k, t_k + h]
    for y(t_k) in box i, ξ(t) ∈ E(c⁺) on the period, and the held input a_k = β(z(t_k)) (+ an error of at
    most ``beta_error`` per component; ``held="beta"``, the tail under A4) or any a_k ∈ [−J, J]×[−T, T]
    (``held="box"``). +inf where anything is undefined (z3 may be 0, Ψ + e may vanish, no a-priori box).
    ``h`` [s] finite > 0; ``splits`` pieces per error axis; ``y_splits``: the inflated box cut into y_splits²
    pieces (sup = max over them); ``envelope`` as in :func:`actuator_feasible`."""
    y1, y2 = _check_boxes(y1, y2)
    splits = _check_splits(splits)
    ys = _check_splits(y_splits, "y_splits")
    env = _envelope_values(envelope)
    k1, k0 = _gains_of(err, envelope)
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not (math.isfinite(h) and h > 0):
        raise ValueError(f"zoh_bound: parameter 'h' must be a finite number > 0, got {h!r}")
    if held not in ("beta", "box"):
        raise ValueError(f"zoh_bound: parameter 'held' must be 'beta' or 'box', got {held!r}")
    if isinstance(beta_error, bool) or not isinstance(beta_error, (int, float)) or not (
            math.isfinite(beta_error) and beta_error >= 0):
        raise ValueError(f"zoh_bound: parameter 'beta_error' must be a finite number >= 0, got {beta_error!r}")
    n = y1.shape[0]
    h = float(h)
    hI = ia.Interval(h)
    # a-priori box: y(t) ∈ cell ⊕ [−ρ, ρ]² on the period if h·sup|ẏ| < ρ over it (S5)
    E, ED = _err_box(err, n)
    rho, ok = _a_priori_rho(field, y1, y2, err, h)
    b1, b2 = _inflate(y1, rho), _inflate(y2, rho)
    J, T = env["max_jerk"], env["max_turn_accel"]

    def reduce(out, keep):
        def mag(x):
            m = np.where(keep, np.maximum(np.abs(x.lo), np.abs(x.hi)), 0.0)
            return np.where(np.isnan(m), np.inf, m).max(axis=1)
        z3max = mag(out["z3"])
        if held == "box":
            d1 = ia.Interval(-J, J) - out["a1"]
            d2 = ia.Interval(-T, T) - out["a2"]
            D1 = out["F1"] + out["G11"] * d1 + out["G12"] * d2
            D2 = out["F2"] + out["G21"] * d1 + out["G22"] * d2
            return z3max, mag(D1), mag(D2), None
        return z3max, mag(out["F1"]), mag(out["F2"]), np.stack([mag(out[k]) for k in ("G11", "G12", "G21",
                                                                                        "G22")], 1)

    c1, c2 = _split_y(b1, b2, ys)
    Es, EDs = _err_box(err, c1.shape[0])
    with np.errstate(all="ignore"):
        parts = _evaluate(field, c1, c2, Es, EDs, k1, k0, splits, err, True, reduce)

    def group(k):
        x = np.concatenate([p[k] for p in parts])
        return x.reshape((n, ys * ys) + x.shape[1:]).max(axis=1)
    z3max, F1, F2 = group(0), group(1), group(2)
    d0 = ia.Interval(float(beta_error))
    if held == "box":
        U1 = d0 + hI * F1
        U2 = d0 + hI * F2
    else:
        G = group(3)
        with np.errstate(all="ignore"):
            g = ia.Interval(G[:, 0]) + G[:, 1]
            g = ia.maximum(g, ia.Interval(G[:, 2]) + G[:, 3]).hi            # ‖Ḡ‖∞
            x = up(h * g)
            growth = widen_up(np.exp(np.where(np.isfinite(x), x, np.inf)))  # e^{h‖Ḡ‖∞} (libm, widened)
            U0 = ((d0 + hI * np.maximum(F1, F2)) * growth).hi
            U1, U2 = ia.Interval(U0), ia.Interval(U0)
            for _ in range(6):                       # U ← |d0| + h(F̄ + Ḡ·U): each iterate is a sup bound
                N1 = d0 + hI * (F1 + G[:, 0] * U1 + G[:, 1] * U2)
                N2 = d0 + hI * (F2 + G[:, 2] * U1 + G[:, 3] * U2)
                U1 = ia.Interval(np.fmin(U1.hi, N1.hi))
                U2 = ia.Interval(np.fmin(U2.hi, N2.hi))
    with np.errstate(all="ignore"):
        W = ia.sqrt(ia.sqr(ia.Interval(U1.hi)) + ia.sqr(ia.Interval(z3max) * U2.hi)).hi
    finite = np.isfinite(z3max) & np.isfinite(F1) & np.isfinite(F2)
    if held == "beta":
        finite &= np.all(np.isfinite(G), axis=1)
    W = np.where(ok & finite & np.isfinite(W), W, np.inf)
    return W


# ---------------------------------------------------------------------------- S5': the structured ZOH bound
def _ell_support_sq(err: ErrorSet, g1: Fraction, g2: Fraction) -> Fraction:
    """c⁺·gᵀP⁻¹g (exact): the square of sup |g1·e + g2·ė| over E(c⁺) (support function of the ellipsoid; the
    ⊗I₂ structure makes it the same for the 2-vector as per axis). Domain: any rationals g1, g2."""
    P11, P12, P22 = err.ellipsoid.P
    q = (g1 * g1 * P22 - 2 * g1 * g2 * P12 + g2 * g2 * P11) / err.ellipsoid.det
    return err.c_plus * q


def ell_feedback_sup(err: ErrorSet) -> float:
    """S_ℓ [m/s³] (S5'), rounded up: sup |ℓ(ξ)| over E(c⁺), ℓ(ξ) = (k1² − k0)·ė + k1k0·e, exactly
    √(c⁺·gᵀP⁻¹g) with g = (k1k0, k1² − k0) (Fractions, then a square root rounded up by exact comparison)."""
    if not isinstance(err, ErrorSet):
        raise ValueError(f"parameter 'err' must be an ErrorSet, got {type(err).__name__}")
    k1, k0 = err.ellipsoid.k1, err.ellipsoid.k0
    return _sqrt_up(_ell_support_sq(err, k1 * k0, k1 * k1 - k0))


def _feedforward(terms, out, A1, A2, w_try=None):
    """D' (S5') in the heading frame (components along w and w⊥) over the (N, S) sub-boxes.

    ``out``: :func:`_core` (dyn=False) over the period's region (y(t) in the inflated box, ξ(t) in the
    error sub-box), ``A1``, ``A2``: the held input a_k, (N, 1) Intervals. Uses the exact identities
    z6 − w⊥·JΨw = (w⊥·ė)/z3 (from ÿ = JΨẏ + ė, ẏ = z3w) against the cancellation of the frame's rotation with
    the field's. With ``w_try`` = W̃ (float ≥ 0): Y3 = frame(y⃛*(z(t))) + frame(w(t)) with |w| ≤ W̃ is met with
    the a_k form, and a1, a2 are eliminated from Ẏ3 (a1 = R3 + z3z6², z3a2 = I3 − 2z4z6): valid only while
    |w| ≤ W̃ (the caller closes the argument by continuity)."""
    _, J, H, D3 = terms
    z3, z4, z6 = out["z3"], out["z4"], out["z6"]
    w = (out["cos"], out["sin"])
    wp = (-w[1], w[0])
    yd, ydd, ED = out["yd"], out["ydd"], out["ed"]
    z6sq = ia.sqr(z6)
    Jw, Jwp = _mv(J, w), _mv(J, wp)
    f11, f22 = _dot(w, Jw), _dot(wp, Jwp)                 # J_f = [w, w⊥]ᵀ JΨ [w, w⊥]
    f21 = _dot(wp, Jw)
    d6 = _dot(wp, ED) / z3                                # = z6 − f21 exactly
    s12 = _meet(z6 + _dot(w, Jwp), d6 + (f21 + _dot(w, Jwp)))   # z6 + f12, two forms of one quantity
    sym = ((J[1] + J[2]) * (ia.sqr(w[0]) - ia.sqr(w[1]))     # f12 + f21 = w·(J + Jᵀ)w⊥
           + (J[3] - J[0]) * (2.0 * (w[0] * w[1])))
    s12 = _meet(s12, d6 + sym)
    R3 = A1 - z3 * z6sq                                   # Y3 = R3 + i·I3 (y⃛ in the heading frame)
    I3 = 2.0 * (z4 * z6) + z3 * A2
    cub = _cub(D3, yd)
    hb = _bil(H, yd, ydd)
    q = (cub[0] + 3.0 * hb[0], cub[1] + 3.0 * hb[1])      # TΨ[ẏ³] + 3HΨ[ẏ, ÿ] (world frame)
    q1, q2 = _dot(w, q), _dot(wp, q)
    if w_try is None:
        dR = -(z4 * z6sq) - 2.0 * (z3 * (z6 * A2))        # Ẏ3 with ȧ = 0
        dI = 2.0 * (A1 * z6) + 3.0 * (z4 * A2)
        m1 = -(f11 * R3) - s12 * I3                       # ((i z6 − J_f)·Y3)_1
        m2 = d6 * R3 - f22 * I3                           # ((i z6 − J_f)·Y3)_2
        return dR + m1 - q1, dI + m2 - q2
    yst = out["ys"]                                       # y⃛*(z(t)), eq. (β); y⃛ = y⃛* + w
    W = ia.Interval(-float(w_try), float(w_try))
    R3 = _meet(R3, _dot(w, yst) + W)
    I3 = _meet(I3, _dot(wp, yst) + W)
    D1 = 3.0 * (z4 * z6sq) - (2.0 * z6 + s12) * I3 - f11 * R3 - q1
    D2 = ((2.0 * z6 + d6) * R3 + (3.0 * (z4 / z3) - f22) * I3 + 2.0 * (z3 * (z6sq * z6))
          - 6.0 * (ia.sqr(z4) * z6) / z3 - q2)
    return D1, D2


def _apriori_radius(speed, h, n):
    """The a-priori fixed point of S5/S6 and S6-R: ρ (n,) [m] with h·speed(ρ) < ρ, and the rows where one was found
    (bool (n,)). ``speed(ρ)`` (n,) is an upper bound of the speed that matters over the start set grown by ρ
    (``speed(None)``: the start set itself); then the motion cannot leave the grown set within h (|Δ| ≤ t·speed
    < ρ while it is inside). ρ starts at 1.25·h·speed(None) and a row not yet proved takes 1.25·h·speed(ρ), at
    most 4 times; each row's outcome depends on its own values only."""
    rho = up(up(h * speed(None)) * 1.25)
    ok = np.isfinite(rho)
    rho = np.where(ok, rho, 0.0)
    good = np.zeros(n, bool)
    for _ in range(4):
        hs = up(h * speed(rho))
        good = np.isfinite(hs) & (hs < rho)
        if np.all(good | ~ok):
            break
        rho = np.where(good | ~ok, rho, up(hs * 1.25))
        rho = np.where(np.isfinite(rho), rho, 0.0)
    return rho, ok & good


def _a_priori_rho(field, y1, y2, err, h):
    """ρ (N,) [m] with h·sup|ẏ| < ρ over (cell ⊕ [−ρ, ρ]²) × E(c⁺) (then y(t) stays in that box on the period:
    |y(t) − y(t_k)| ≤ t·sup|ẏ| < ρ while it is inside, so it cannot reach the boundary), and the rows where
    one was found (bool (N,))."""
    n = y1.shape[0]
    E, ED = _err_box(err, n)

    def speed(rho):
        b1, b2 = (y1, y2) if rho is None else (_inflate(y1, rho), _inflate(y2, rho))
        return flat_box(field, b1, b2, E, ED, 1)["z3"].hi
    return _apriori_radius(speed, h, n)


# ---------------------------------------------------------------------------- S5'': the joint mean-value bound
class _Dual:
    """Interval forward-mode value + gradient: ``v`` an Interval, ``d`` a list of K Intervals or None (= 0).
    Every operation is the interval extension of the value and of its derivative (product/quotient/chain rules),
    so for any point of the region the true value and gradient lie in ``v`` and ``d`` (outward rounded)."""

    __slots__ = ("v", "d")

    def __init__(self, v, d):
        self.v, self.d = v, d

    @staticmethod
    def const(v, k):
        return _Dual(v, [None] * k)

    def __add__(self, o):
        if isinstance(o, _Dual):
            return _Dual(self.v + o.v, [p if q is None else q if p is None else p + q for p, q in zip(self.d, o.d)])
        return _Dual(self.v + o, self.d)

    __radd__ = __add__

    def __neg__(self):
        return _Dual(-self.v, [None if p is None else -p for p in self.d])

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if isinstance(o, _Dual):
            d = []
            for p, q in zip(self.d, o.d):
                t = None if p is None else p * o.v
                u = None if q is None else self.v * q
                d.append(t if u is None else u if t is None else t + u)
            return _Dual(self.v * o.v, d)
        return _Dual(self.v * o, [None if p is None else p * o for p in self.d])

    __rmul__ = __mul__

    def __truediv__(self, o):
        if not isinstance(o, _Dual):
            return _Dual(self.v / o, [None if p is None else p / o for p in self.d])
        v = self.v / o.v
        d = []
        for p, q in zip(self.d, o.d):        # (a/b)' = (a' − (a/b)·b')/b
            if p is None and q is None:
                d.append(None)
            elif q is None:
                d.append(p / o.v)
            elif p is None:
                d.append(-(v * q) / o.v)
            else:
                d.append((p - v * q) / o.v)
        return _Dual(v, d)


def _dsqr(a: _Dual) -> _Dual:
    return _Dual(ia.sqr(a.v), [None if p is None else 2.0 * (a.v * p) for p in a.d])


def _dsqrt(a: _Dual) -> _Dual:
    v = ia.sqrt(a.v)
    return _Dual(v, [None if p is None else p / (2.0 * v) for p in a.d])


def _joint_G(terms, E, ED, OM, k1, k0, world=False):
    """G = D' − ℓ(ξ) in the heading frame (components along w and w⊥), second form of S5' (a_k eliminated:
    y⃛ = y⃛*(z) + w, ω = frame components of w), as a function of (e, ė, ω) for y in the box (field terms
    are interval constants). E, ED, OM: pairs of _Dual (or anything supporting + − × /). Formula (S5''):

        D1 = 3z4z6² − (2z6 + s12)·I3 − f11·R3 − w·q,   D2 = (2z6 + d6)·R3 + (3z4/z3 − f22)·I3 + 2z3z6³
             − 6z4²z6/z3 − w⊥·q,   R3 = w·y⃛* + ω1,  I3 = w⊥·y⃛* + ω2,  q = TΨ[ẏ³] + 3HΨ[ẏ, ÿ],
        d6 = (w⊥·ė)/z3 (= z6 − f21), s12 = z6 + f12, f_ij = [w, w⊥]ᵀJΨ[w, w⊥],  G = (D1 − w·ℓ, D2 − w⊥·ℓ)."""
    psi, J, H, D3 = terms
    yd = (E[0] + psi[0], E[1] + psi[1])
    ydd = (ED[0] + (yd[0] * J[0] + yd[1] * J[1]), ED[1] + (yd[0] * J[2] + yd[1] * J[3]))
    z3 = _dsqrt(_dsqr(yd[0]) + _dsqr(yd[1]))
    w = (yd[0] / z3, yd[1] / z3)
    wp = (-w[1], w[0])
    dot = lambda a, b: a[0] * b[0] + a[1] * b[1]              # noqa: E731
    mv = lambda v: (v[0] * J[0] + v[1] * J[1], v[0] * J[2] + v[1] * J[3])   # noqa: E731
    z4 = dot(w, ydd)
    z6 = dot(wp, ydd) / z3
    s0, s1, p = _dsqr(yd[0]), _dsqr(yd[1]), yd[0] * yd[1]
    hq = tuple(s0 * H[4 * i] + 2.0 * (p * H[4 * i + 1]) + s1 * H[4 * i + 3] for i in range(2))
    Jydd = mv(ydd)
    ys = tuple(hq[i] + Jydd[i] - k1 * ED[i] - k0 * E[i] for i in range(2))          # y⃛*, eq. (β)
    Jw, Jwp = mv(w), mv(wp)
    f11, f22, f12 = dot(w, Jw), dot(wp, Jwp), dot(w, Jwp)
    d6 = dot(wp, ED) / z3
    s12 = z6 + f12
    R3 = dot(w, ys) + OM[0]
    I3 = dot(wp, ys) + OM[1]
    m = yd[0] * ydd[1] + yd[1] * ydd[0]
    c0, c1 = s0 * yd[0], s1 * yd[1]
    q = tuple(c0 * D3[8 * i] + 3.0 * ((s0 * yd[1]) * D3[8 * i + 1]) + 3.0 * ((yd[0] * s1) * D3[8 * i + 3])
              + c1 * D3[8 * i + 7]
              + 3.0 * ((yd[0] * ydd[0]) * H[4 * i] + m * H[4 * i + 1] + (yd[1] * ydd[1]) * H[4 * i + 3])
              for i in range(2))
    z6sq = _dsqr(z6)
    D1 = 3.0 * (z4 * z6sq) - (2.0 * z6 + s12) * I3 - f11 * R3 - dot(w, q)
    D2 = ((2.0 * z6 + d6) * R3 + (3.0 * (z4 / z3) - f22) * I3 + 2.0 * (z3 * (z6sq * z6))
          - 6.0 * (_dsqr(z4) * z6) / z3 - dot(wp, q))
    kk = ia.Interval(k1) * k1 - k0
    kp = ia.Interval(k1) * k0
    lf = (ED[0] * kk + E[0] * kp, ED[1] * kk + E[1] * kp)        # ℓ(ξ) (world frame)
    if world:           # G in the world frame: D' = D1·w + D2·w⊥, minus ℓ
        return D1 * w[0] + D2 * wp[0] - lf[0], D1 * w[1] + D2 * wp[1] - lf[1]
    return D1 - dot(w, lf), D2 - dot(wp, lf)


def _pinv_iv(err: ErrorSet):
    """(P⁻¹)₁₁, (P⁻¹)₁₂, (P⁻¹)₂₂ as outward float Intervals of the exact rationals."""
    el = err.ellipsoid
    vals = (el.P[2] / el.det, -el.P[1] / el.det, el.P[0] / el.det)
    return tuple(ia.Interval(_float_down(x), _float_up(x)) for x in vals)


def _lin_sup(err: ErrorSet, A, B):
    """sup over ξ ∈ E(c⁺) of |A·e + B·ė| (rounded up) for POINT 2×2 matrices A, B (each a tuple of four (N,)
    float arrays, row-major): √(c⁺·λ_max(M)), M = p11·AAᵀ + p12·(ABᵀ + BAᵀ) + p22·BBᵀ (p = P⁻¹ entries),
    the support function of E under the ⊗I₂ structure (|Lξ| ≤ √(c⁺ λ_max(L(P⁻¹⊗I)Lᵀ)) for V(ξ) ≤ c⁺,
    attained). λ_max of the symmetric 2×2 M by (m11 + m22)/2 + √(((m11 − m22)/2)² + m12²) in intervals."""
    p11, p12, p22 = _pinv_iv(err)
    A = [ia.Interval(x) for x in A]
    B = [ia.Interval(x) for x in B]

    def row(X, i):
        return X[2 * i], X[2 * i + 1]

    def rr(X, Y, i, j):
        xi, yj = row(X, i), row(Y, j)
        return xi[0] * yj[0] + xi[1] * yj[1]
    M = {}
    for i, j in ((0, 0), (0, 1), (1, 1)):
        M[i, j] = p11 * rr(A, A, i, j) + p12 * (rr(A, B, i, j) + rr(B, A, i, j)) + p22 * rr(B, B, i, j)
    half = 0.5 * (M[0, 0] - M[1, 1])
    lam = 0.5 * (M[0, 0] + M[1, 1]) + ia.sqrt(ia.sqr(half) + ia.sqr(M[0, 1]))
    cp = ia.Interval(_float_up(err.c_plus))
    return ia.sqrt(ia.Interval(np.maximum(lam.hi, 0.0)) * cp.hi).hi


def _joint_bound(field, c1, c2, err: ErrorSet, k1, k0, splits, w_try):
    """Ḡ (M,) [m/s³] ≥ sup |D' − ℓ(ξ)| (S5'') over y ∈ box i, ξ ∈ E(c⁺), |w| ≤ w_try (second form: valid
    while |w| ≤ w_try). Centred (mean-value) form in (ξ, ω) on each error sub-box s (centre ξ_s, ω = 0), y an
    interval parameter: for every y in the box, ξ in sub-box s and ω in [−w_try, w_try]²,
    G(y, ξ, ω) ∈ G([y], ξ_s, 0) + [∇_ξG]·(ξ − ξ_s) + [∇_ωG]·ω, the gradient enclosed by :class:`_Dual` over
    [y] × sub-box × ω-box (convex, contains the segment from (ξ_s, 0)), so the mean-value theorem applies per
    component. The sup is the max over the kept sub-boxes (those that may meet E(c⁺)) of |that interval|;
    the overestimation is quadratic in the sub-box width (``splits`` pieces per error axis)."""
    n = c1.shape[0]
    S = splits ** 4
    Es, EDs = _err_box(err, n)
    W = ia.Interval(-float(w_try), float(w_try))
    out_G = np.empty(n)
    K = 6
    for sl in _batches(n, S):
        terms = _field_terms(field, c1[sl], c2[sl], True)
        sub = _error_subboxes([Es[0][sl], Es[1][sl]], [EDs[0][sl], EDs[1][sl]], splits)
        keep = _keep(err, sub[:2], sub[2:])
        with np.errstate(all="ignore"):
            cen = [0.5 * x.lo + 0.5 * x.hi for x in sub]                     # float centres (exact points)
            dev = [ia.Interval(x.lo) - c for x, c in zip(sub, cen)]          # ξ − ξ_s ∈ [lo − c, hi − c]
            dev = [ia.Interval(d.lo, (ia.Interval(x.hi) - c).hi) for d, x, c in zip(dev, sub, cen)]
            t0 = [[_Dual.const(x, 0) for x in t] for t in terms]
            p = [_Dual.const(ia.Interval(c), 0) for c in cen]
            zero = _Dual.const(ia.Interval(np.zeros_like(cen[0])), 0)
            g0 = _joint_G(t0, p[0:2], p[2:4], (zero, zero), k1, k0)
            tk = [[_Dual.const(x, K) for x in t] for t in terms]
            var = []
            for j, x in enumerate([*sub, W, W]):
                d = [None] * K
                d[j] = ia.Interval(1.0)
                var.append(_Dual(x, d))
            G = _joint_G(tk, var[0:2], var[2:4], var[4:6], k1, k0)
            # split G = G([y], 0, 0) + L_c·ξ + R(ξ, ω): L_c a point matrix (the float gradient at ξ = 0, ω = 0,
            # y = the box centre, any float matrix is valid), sup_E |L_c ξ| exact (_lin_sup), and the remainder
            # R = G − G(0) − L_c ξ by the centred form on each sub-box (its gradient is ∇G − L_c)
            ym = [ia.Interval(0.5 * x.lo + 0.5 * x.hi) for x in (c1[sl], c2[sl])]
            tm = [[_Dual.const(x, K) for x in t] for t in _field_terms(field, ym[0], ym[1], True)]
            zk = _Dual.const(ia.Interval(np.zeros(keep.shape[0])[:, None]), K)
            var0 = []
            for j in range(K):
                d = [None] * K
                d[j] = ia.Interval(1.0)
                var0.append(_Dual(zk.v, d))
            Gm = _joint_G(tm, var0[0:2], var0[2:4], var0[4:6], k1, k0)
            Lc = [[np.zeros(keep.shape[0]) if dj is None else (0.5 * dj.lo + 0.5 * dj.hi)[:, 0] for dj in gi.d]
                  for gi in Gm]
            Lc = [[np.where(np.isfinite(x), x, 0.0) for x in row] for row in Lc]
            lin = _lin_sup(err, (Lc[0][0], Lc[0][1], Lc[1][0], Lc[1][1]), (Lc[0][2], Lc[0][3], Lc[1][2], Lc[1][3]))
            t0z = [[_Dual.const(x, 0) for x in t] for t in terms]
            zz = _Dual.const(ia.Interval(np.zeros(keep.shape[0])[:, None]), 0)
            gz = _joint_G(t0z, (zz, zz), (zz, zz), (zz, zz), k1, k0)
            G0 = ia.sqrt(ia.sqr(gz[0].v) + ia.sqr(gz[1].v)).hi[:, 0]
            comp = []
            for i, (gi, g0i, gzi) in enumerate(zip(G, g0, gz)):
                acc = g0i.v - gzi.v                                           # G(ξ_s) − G(0) ...
                for j in range(4):
                    acc = acc - ia.Interval(Lc[i][j][:, None]) * ia.Interval(cen[j])   # ... − L_c ξ_s
                for j, dj in enumerate(gi.d):
                    lcj = ia.Interval(Lc[i][j][:, None]) if j < 4 else ia.Interval(0.0)
                    dj = (ia.Interval(0.0) if dj is None else dj) - lcj
                    acc = acc + dj * (dev[j] if j < 4 else W)
                comp.append(acc)
            mag = ia.sqrt(ia.sqr(comp[0]) + ia.sqr(comp[1])).hi
            mag = np.where(np.isnan(mag), np.inf, mag)
            rem = np.where(keep, mag, 0.0).max(axis=1)
            tot = (ia.Interval(G0) + lin) + rem
            val = np.where(np.isnan(tot.hi) | ~np.isfinite(lin), np.inf, tot.hi)
            val = np.where(np.any(keep, axis=1), val, 0.0)
        out_G[sl] = val
    return out_G

def _held_dprime(field, c1, c2, A1, A2, err: ErrorSet, k1, k0, splits, w_try=None):
    """sup|D'| (S5') over y ∈ box i of (c1, c2), ξ ∈ E(c⁺) (``splits``⁴ sub-boxes, pruned) and the held input
    a_k ∈ (A1[i], A2[i]): (D_a, D_w), each (M,) [m/s³] (+inf where undefined). D_a is valid unconditionally,
    D_w (the second form of :func:`_feedforward`) while |w| ≤ ``w_try`` (+inf when ``w_try`` is None)."""
    Es, EDs = _err_box(err, c1.shape[0])
    S = splits ** 4
    parts = []
    for sl in _batches(c1.shape[0], S):
        terms = _field_terms(field, c1[sl], c2[sl], True)
        sub = _error_subboxes([Es[0][sl], Es[1][sl]], [EDs[0][sl], EDs[1][sl]], splits)
        keep = _keep(err, sub[:2], sub[2:])
        with np.errstate(all="ignore"):
            out = _core(terms, sub[:2], sub[2:], k1, k0, False)
            A1s, A2s = _ymat(A1[sl]), _ymat(A2[sl])

            def sup(wt):                               # max over the kept sub-boxes of |D'| (NaN: unknown)
                D1, D2 = _feedforward(terms, out, A1s, A2s, wt)
                m = ia.sqrt(ia.sqr(D1) + ia.sqr(D2)).hi
                return np.where(keep, np.where(np.isnan(m), np.inf, m), 0.0).max(axis=1)
            d_a = sup(None)
            parts.append((d_a, np.full(len(d_a), np.inf) if w_try is None else sup(w_try)))
    return (np.concatenate([p[0] for p in parts]) if parts else np.zeros(0),
            np.concatenate([p[1] for p in parts]) if parts else np.zeros(0))


def zoh_terms(field, y1, y2, err: ErrorSet, envelope, h: float, splits: int = 2, y_splits: int = 1,
              held: str = "beta", beta_error: float = 0.0, w_try: float | None = None, joint: bool = False) -> dict:
    """The pieces of the structured bound (S5') for N cells: dict of (N,) float arrays
    ``D`` [m/s³] ≥ sup|D'| over the period's region, ``S_l`` [m/s³] = S_ℓ, ``w0`` [m/s²] ≥ |w(t_k)|,
    ``L`` [1/s] = k1, ``rho`` [m] the a-priori inflation, ``W`` [m/s²] the bound (as :func:`zoh_bound`),
    ``G`` [m/s³] ≥ sup|D' − ℓ| (S5'', joint mean-value bound, valid while |w| ≤ w_try; +inf unless ``joint``).
    ``joint`` (bool): also use S5'' (Grönwall on Ḡ alone, closed by continuity when < w_try; measured: tighter
    than D̄ + S_ℓ only on y-boxes narrower than ~0.02 m, slower). Domains as in :func:`zoh_bound`."""
    y1, y2 = _check_boxes(y1, y2)
    splits = _check_splits(splits)
    ys = _check_splits(y_splits, "y_splits")
    env = _envelope_values(envelope)
    k1, k0 = _gains_of(err, envelope)
    h = _check_h(h)
    if held not in ("beta", "box"):
        raise ValueError(f"zoh_bound: parameter 'held' must be 'beta' or 'box', got {held!r}")
    beta_error = _check_beta_error(beta_error)
    if w_try is None:
        w_try = err.W_max
    if isinstance(w_try, bool) or not isinstance(w_try, (int, float)) or not (math.isfinite(w_try) and w_try > 0):
        raise ValueError(f"zoh_bound: parameter 'w_try' must be a finite number > 0, got {w_try!r}")
    w_try = float(w_try)
    if not isinstance(joint, (bool, np.bool_)):
        raise ValueError(f"zoh_bound: parameter 'joint' must be a bool, got {joint!r}")
    n = y1.shape[0]
    rho, ok = _a_priori_rho(field, y1, y2, err, h)
    # the held input a_k: β over the cell × E(c⁺) (widened by beta_error), or any input of the action box
    E0, ED0 = _err_box(err, n)
    with np.errstate(all="ignore"):
        bk = beta_box(field, y1, y2, (E0[0], E0[1]), (ED0[0], ED0[1]), k1, k0, splits=splits, prune=err)
    db = ia.Interval(-beta_error, beta_error)
    J, T = env["max_jerk"], env["max_turn_accel"]
    z3cell = flat_box(field, y1, y2, (E0[0], E0[1]), (ED0[0], ED0[1]), splits, prune=err)["z3"].hi
    if held == "beta":
        A1, A2 = bk[0] + db, bk[1] + db
        with np.errstate(all="ignore"):   # |w(t_k)| = |M·d0| ≤ √(1 + z3²)·|d0|∞
            w0 = (ia.sqrt(1.0 + ia.sqr(ia.Interval(z3cell))) * beta_error).hi if beta_error > 0 else np.zeros(n)
    else:
        A1, A2 = ia.Interval(np.full(n, -J), np.full(n, J)), ia.Interval(np.full(n, -T), np.full(n, T))
        with np.errstate(all="ignore"):
            d1, d2 = A1 - bk[0], A2 - bk[1]
            m1 = np.maximum(np.abs(d1.lo), np.abs(d1.hi))
            m2 = np.maximum(np.abs(d2.lo), np.abs(d2.hi))
            w0 = ia.sqrt(ia.sqr(ia.Interval(m1)) + ia.sqr(ia.Interval(z3cell) * m2)).hi
    b1, b2 = _inflate(y1, rho), _inflate(y2, rho)
    c1, c2 = _split_y(b1, b2, ys)
    rep = ys * ys
    A1r = ia.Interval(np.repeat(A1.lo, rep), np.repeat(A1.hi, rep))
    A2r = ia.Interval(np.repeat(A2.lo, rep), np.repeat(A2.hi, rep))
    D_a, D_w = _held_dprime(field, c1, c2, A1r, A2r, err, k1, k0, splits, w_try)
    S_l = ell_feedback_sup(err)
    # Grönwall (S5'): |w(t)| ≤ |w0|·e^{k1 t} + (D̄ + S_ℓ)(e^{k1 t} − 1)/k1, t ≤ h
    x = up(k1 * h)
    growth = float(widen_up(math.exp(x)))
    phi = float(up(up(growth - 1.0) / k1))

    def gronwall(D):
        with np.errstate(all="ignore"):
            return up(up(up(D + S_l) * phi) + up(w0 * growth))
    D_a = D_a.reshape(n, rep).max(axis=1)      # valid unconditionally
    D_w = D_w.reshape(n, rep).max(axis=1)      # valid while |w| ≤ w_try
    W_a, W_w = gronwall(D_a), gronwall(D_w)
    closed = W_w < w_try            # continuity: then |w| ≤ W_w < w_try on the whole period
    W = np.where(closed, np.minimum(W_w, W_a), W_a)
    # S5'': the joint mean-value bound of D' − ℓ (valid while |w| ≤ w_try, closed by the same continuity argument)
    if joint:
        G_j = _joint_bound(field, c1, c2, err, k1, k0, splits, w_try).reshape(n, rep).max(axis=1)
        with np.errstate(all="ignore"):
            W_j = up(up(G_j * phi) + up(w0 * growth))
        W = np.where(W_j < w_try, np.minimum(W, W_j), W)
    else:
        G_j = np.full(n, np.inf)
    D = np.where(closed, np.minimum(D_w, D_a), D_a)
    finite = ok & np.isfinite(W) & np.isfinite(A1.lo) & np.isfinite(A1.hi) & np.isfinite(A2.lo) & np.isfinite(A2.hi)
    W = np.where(finite, W, np.inf)
    return {"D": D, "D_a": D_a, "D_w": D_w, "G": G_j, "S_l": np.full(n, S_l), "w0": w0, "L": np.full(n, k1),
            "rho": rho, "W": W}


def _check_h(h):
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not (math.isfinite(h) and h > 0):
        raise ValueError(f"zoh_bound: parameter 'h' must be a finite number > 0, got {h!r}")
    return float(h)


def _check_beta_error(beta_error):
    if isinstance(beta_error, bool) or not isinstance(beta_error, (int, float)) or not (
            math.isfinite(beta_error) and beta_error >= 0):
        raise ValueError(f"zoh_bound: parameter 'beta_error' must be a finite number >= 0, got {beta_error!r}")
    return float(beta_error)


def zoh_bound(field, y1, y2, err: ErrorSet, envelope, h: float, splits: int = 2, held: str = "beta",
              beta_error: float = 0.0, y_splits: int = 1, method: str = "structured") -> np.ndarray:
    """W_cell (N,) [m/s²]: a rigorous upper bound of sup |w(t)| = |M(z(t))·(a_k − β(z(t)))| over
    t ∈ [t_k, t_k + h] for y(t_k) in box i, ξ(t) ∈ E(c⁺) on the period (first exit, S2), and the held input
    a_k = β(z(t_k)) (+ at most ``beta_error`` per component; ``held="beta"``, the tail under A4) or any
    a_k ∈ [−J, J]×[−T, T] (``held="box"``). +inf where anything is undefined (z3 may be 0, Ψ + e may vanish,
    no a-priori box). ``h`` [s] finite > 0; ``splits`` ∈ [1, 8] pieces per error axis; ``y_splits`` ∈ [1, 8]:
    the inflated box cut into y_splits² pieces (sup = max over them); ``envelope`` as in
    :func:`actuator_feasible`. ``method``: "structured" (S5', the default: exact ellipsoid term + interval
    feed-forward) or "forward" (S5: interval forward-mode dβ/dt, looser, kept for comparison)."""
    if method == "forward":
        return _zoh_forward(field, y1, y2, err, envelope, h, splits=splits, held=held, beta_error=beta_error,
                            y_splits=y_splits)
    if method != "structured":
        raise ValueError(f"zoh_bound: parameter 'method' must be 'structured' or 'forward', got {method!r}")
    return zoh_terms(field, y1, y2, err, envelope, h, splits=splits, y_splits=y_splits, held=held,
                     beta_error=beta_error)["W"]


# ============================================================================ S6: the sampled-data error set
#: manifest format of :meth:`SampledErrorSet.to_dict`
SAMPLED_FORMAT = "followset.error_set/2"
#: pieces of [0, h] on which the intersample check G(s) ⪰ 0 is evaluated (exact rational intervals)
_MU_PIECES = 64


def _mat_mul(X, Y):
    return tuple(tuple(sum(X[i][k] * Y[k][j] for k in range(2)) for j in range(2)) for i in range(2))


def _mat_t(X):
    return ((X[0][0], X[1][0]), (X[0][1], X[1][1]))


def _mat_add(*Xs):
    return tuple(tuple(sum(X[i][j] for X in Xs) for j in range(2)) for i in range(2))


def _sym_P(ell: Ellipsoid):
    P11, P12, P22 = ell.P
    return ((P11, P12), (P12, P22))


def sampled_matrix(s: Fraction, k1: Fraction, k0: Fraction):
    """F(s) (exact): the error map over a held period of length s ≥ 0 with no disturbance (S6),
    (e, ė)(t_k + s) = F(s)·(e, ė)(t_k) per axis; F(s) = I + s·A_c + s²·B, B = [[−k0/2, −k1/2], [0, 0]]."""
    return ((1 - k0 * s * s / 2, s - k1 * s * s / 2), (-k0 * s, 1 - k1 * s))


def _psd2(M) -> bool:
    """M (2×2 symmetric Fractions) ⪰ 0, exactly."""
    return M[0][0] >= 0 and M[1][1] >= 0 and M[0][0] * M[1][1] - M[0][1] * M[1][0] >= 0


def _contraction(ell: Ellipsoid, h: Fraction) -> Fraction:
    """ρ̄ (exact rational, 6 significant digits, rounded up and checked): F(h)ᵀPF(h) ⪯ ρ̄²P, i.e. ‖F(h)ξ‖_P ≤ ρ̄‖ξ‖_P."""
    P = _sym_P(ell)
    F = sampled_matrix(h, ell.k1, ell.k0)
    FPF = _mat_mul(_mat_t(F), _mat_mul(P, F))
    Pf = np.array([[float(x) for x in row] for row in P])
    L = np.linalg.cholesky(Pf)
    Ff = np.array([[float(x) for x in row] for row in F])
    rho_f = float(np.linalg.norm(L.T @ Ff @ np.linalg.inv(L.T), 2))
    rho = Fraction(math.ceil(rho_f * 1e6 + 1), 10**6)
    for _ in range(60):
        if _psd2(_mat_add(tuple(tuple(rho * rho * x for x in row) for row in P),
                          tuple(tuple(-x for x in row) for row in FPF))):
            return rho
        rho += Fraction(1, 10**6)
    raise EllipsoidError(f"sampled error set: no contraction bound found for F(h) at h = {float(h)} s")


def _riv_mul(a, b):
    p = (a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1])
    return (min(p), max(p))


def _intersample_check(ell: Ellipsoid, h: Fraction, pieces: int = _MU_PIECES) -> bool:
    """True if ‖F(s)ξ‖_P ≤ ‖ξ‖_P for every s ∈ [0, h] (μ = 1, S6), proved exactly: with (L),
    P − F(s)ᵀPF(s) = s·G(s), G(s) = Q + αP − s·C2 − s²·C3 − s³·C4 (C2 = AᵀPA + BᵀP + PB, C3 = AᵀPB + BᵀPA,
    C4 = BᵀPB, A = A_c), and G(s) ⪰ 0 is checked on ``pieces`` sub-intervals of [0, h] in exact rational
    interval arithmetic (G11 > 0 and det G ≥ 0 on each)."""
    k1, k0 = ell.k1, ell.k0
    P = _sym_P(ell)
    A = ((Fraction(0), Fraction(1)), (-k0, -k1))
    B = ((-k0 / 2, -k1 / 2), (Fraction(0), Fraction(0)))
    At, Bt = _mat_t(A), _mat_t(B)
    C2 = _mat_add(_mat_mul(At, _mat_mul(P, A)), _mat_mul(Bt, P), _mat_mul(P, B))
    C3 = _mat_add(_mat_mul(At, _mat_mul(P, B)), _mat_mul(Bt, _mat_mul(P, A)))
    C4 = _mat_mul(Bt, _mat_mul(P, B))
    G0 = _mat_add(((ell.q[0], Fraction(0)), (Fraction(0), ell.q[1])),
                  tuple(tuple(ell.alpha * x for x in row) for row in P))
    for j in range(pieces):
        lo, hi = h * j / pieces, h * (j + 1) / pieces
        pw = [(lo ** k, hi ** k) for k in (1, 2, 3)]            # s^k over [lo, hi], s ≥ 0: monotone
        g = [[None, None], [None, None]]
        for i in range(2):
            for k in range(2):
                acc = (G0[i][k], G0[i][k])
                for C, (pl, ph) in zip((C2, C3, C4), pw):
                    t = _riv_mul((-C[i][k], -C[i][k]), (pl, ph))
                    acc = (acc[0] + t[0], acc[1] + t[1])
                g[i][k] = acc
        if not g[0][0][0] > 0:
            return False
        d = _riv_mul(g[0][0], g[1][1])
        o = _riv_mul(g[0][1], g[1][0])
        if not d[0] - o[1] >= 0:
            return False
    return True


def _disturbance_gain_sq(ell: Ellipsoid, h: Fraction) -> Fraction:
    """N² (exact): ‖d(s)‖²_P ≤ D̄²·N² for s ∈ [0, h] when |d_e| ≤ D̄s³/6, |d_ė| ≤ D̄s²/2 (S6; increasing in s)."""
    P11, P12, P22 = ell.P
    a, b = h ** 3 / 6, h ** 2 / 2
    return P11 * a * a + 2 * abs(P12) * a * b + P22 * b * b


def _region_attr(name: str, doc: str) -> property:
    """A read-only attribute of :class:`SampledErrorSet` taken from its region (one place for the forwarding)."""
    return property(lambda self: getattr(self.region, name), doc=doc)


@dataclasses.dataclass(frozen=True)
class SampledErrorSet:
    """The tracking-error set of the sampled loop (S6): E(c) at the sampling instants, E(c_i) in between.

    Exact: ``ellipsoid`` (P of (L), used as a norm), ``h`` [s] the control period, ``r`` [m/s] the map's error
    radius (the largest |e| at *any* time), ``c`` the sample level, ``rho`` ρ̄ with ‖F(h)‖_P ≤ ρ̄ < 1, ``N2``
    the disturbance gain N². ``region``: the :class:`ErrorSet` E(c_i), c_i = (2 − ρ̄)²·c, e-radius r, which
    holds ξ(t) for every t (every interval enclosure of the tail, the robust follow set and the disturbance
    of the robust viable set use it). ``D_max`` [m/s³] (rounded down, N·D_max ≤ (1 − ρ̄)·√c exactly): a cell
    passes the ZOH proof when sup|D'| ≤ D_max there. Floats of the sample level for the shield's end test
    ξᵀ(P⊗I₂)ξ ≤ c: ``P11``, ``P12``, ``P22``, ``c_float``; ``e_max``, ``ed_max`` are the region's.
    """

    ellipsoid: Ellipsoid
    h: Fraction
    r: Fraction
    c: Fraction
    rho: Fraction
    N2: Fraction
    D_max: float
    region: ErrorSet

    e_max = _region_attr("e_max", "[m/s] largest |e| at any time (the region's, = r)")
    ed_max = _region_attr("ed_max", "[m/s²] ≥ largest |ė| at any time (the region's)")
    P11 = _region_attr("P11", "P₁₁ as a float (the end test's quadratic form; the same P at every level)")
    P12 = _region_attr("P12", "P₁₂ as a float")
    P22 = _region_attr("P22", "P₂₂ as a float")

    @property
    def c_float(self) -> float:
        """The sample level c rounded DOWN to a float (the end test ξᵀPξ ≤ c_float then implies ξ ∈ E(c))."""
        return _float_down(self.c)

    @property
    def e_sample(self) -> float:
        """[m/s] largest |e| at the sampling instants (rounded up)."""
        return _sqrt_up(self.c * self.ellipsoid.Pinv11)

    def V(self, e, ed) -> np.ndarray:
        """ξᵀ(P⊗I₂)ξ in floats (not rigorous)."""
        return self.region.V(e, ed)

    def contains(self, e, ed) -> np.ndarray:
        """ξ ∈ E(c) (the sample-time set) in floats (not rigorous; the shield's end test and tests)."""
        return self.V(e, ed) <= self.c_float

    def to_dict(self) -> dict:
        """JSON-safe dict (exact rationals as 'p/q'); :meth:`from_dict` recomputes and compares every entry."""
        el = self.ellipsoid
        return {"format": SAMPLED_FORMAT, "k1": _rat_str(el.k1), "k0": _rat_str(el.k0),
                "alpha": _rat_str(el.alpha), "Q": [_rat_str(x) for x in el.q], "P": [_rat_str(x) for x in el.P],
                "kappa": _rat_str(el.kappa), "h": _rat_str(self.h), "r": _rat_str(self.r), "c": _rat_str(self.c),
                "rho": _rat_str(self.rho), "N2": _rat_str(self.N2), "D_max": self.D_max, "e_max": self.e_max,
                "ed_max": self.ed_max, "e_box": self.region.e_box, "ed_box": self.region.ed_box,
                "P11": self.P11, "P12": self.P12, "P22": self.P22, "c_float": self.c_float}

    @classmethod
    def from_dict(cls, d, where: str = "error_set") -> "SampledErrorSet":
        """Inverse of :meth:`to_dict`, strict: exactly its keys, the ellipsoid re-checked, every value recomputed
        by :func:`sampled_error_set` from (ellipsoid, r, h) and compared for equality."""
        keys = {"format", "k1", "k0", "alpha", "Q", "P", "kappa", "h", "r", "c", "rho", "N2", "D_max", "e_max",
                "ed_max", "e_box", "ed_box", "P11", "P12", "P22", "c_float"}
        if isinstance(d, dict) and d.get("format") == FORMAT:
            raise EllipsoidError(f"{where}: format {FORMAT!r} is the continuous-time error set, no longer accepted "
                                 f"(the tail proof now uses the sampled-data set {SAMPLED_FORMAT!r}); re-certify")
        ell = _parse_manifest(d, where, keys, SAMPLED_FORMAT)
        r = _positive_float_rational(where, "r", d["r"])
        h = _positive_float_rational(where, "h", d["h"])
        return _matches_recomputed(d, where, keys, sampled_error_set(ell, float(r), float(h)))


def sampled_error_set(ell: Ellipsoid, r: float, h: float) -> SampledErrorSet:
    """S6's error set for the gains of ``ell`` (P of (L) as the norm), error radius ``r`` [m/s] (finite > 0: |e|
    at any time) and control period ``h`` [s] (finite > 0). Raises :class:`EllipsoidError` when the sampled loop
    does not contract at this h (ρ̄ ≥ 1) or E expands between samples (G(s) ⪰ 0 fails on [0, h]): the period
    is then too long for these gains, and the message says so."""
    check_ellipsoid(ell, ell.k1, ell.k0)
    R, H = _frac("r", r), _frac("h", h)
    if R <= 0:
        raise ValueError(f"sampled_error_set: parameter 'r' must be > 0, got {r!r}")
    if H <= 0:
        raise ValueError(f"sampled_error_set: parameter 'h' must be > 0, got {h!r}")
    rho = _contraction(ell, H)
    if rho >= 1:
        raise EllipsoidError(f"sampled error set: the held-input loop does not contract at control period h = {h} s "
                             f"(‖F(h)‖_P ≤ {float(rho):.6g} is not < 1) for gains k1 = {float(ell.k1)}, "
                             f"k0 = {float(ell.k0)}: use a shorter control period")
    if not _intersample_check(ell, H):
        raise EllipsoidError(f"sampled error set: E expands between samples at control period h = {h} s (the "
                             f"check P − F(s)ᵀPF(s) ⪰ 0 on [0, h] fails) for gains k1 = {float(ell.k1)}, "
                             f"k0 = {float(ell.k0)}: use a shorter control period")
    region = error_set(ell, r)
    c = region.c / (2 - rho) ** 2                 # c_i = (μ + 1 − ρ̄)²·c with μ = 1
    N2 = _disturbance_gain_sq(ell, H)
    bound = (1 - rho) ** 2 * c / N2                # D_max² ≤ (1 − ρ̄)²·c / N²
    D = _sqrt_down(bound)
    if Fraction(D) ** 2 > bound:
        raise EllipsoidError(f"sampled error set: D_max = {D} violates N·D_max <= (1 - rho)·sqrt(c)")
    return SampledErrorSet(ell, H, R, c, rho, N2, D, region)


def sampled_zoh_bound(field, y1, y2, ses: SampledErrorSet, envelope, splits: int = 2, y_splits: int = 1,
                      beta_error: float = 0.0, refine: tuple = ()) -> np.ndarray:
    """D̄ (N,) [m/s³] of S6: a rigorous upper bound of sup|D'| over a held period from y-box i, with the held input
    a_k ∈ β(box × region) (+ ``beta_error``), y(t) in the box inflated by the a-priori ρ and ξ(t) in the region
    E(c_i⁺) (first exit); +inf where anything is undefined. A cell passes the ZOH proof when D̄ ≤ ``ses.D_max``.
    Same enclosure as the unconditional D̄ of :func:`zoh_terms` (its ``D_a``), at period ``ses.h``.

    ``refine``: a sequence of ints k ∈ [2, 8]; after each pass, the boxes whose D̄ still exceeds D_max are cut
    into k × k pieces (each with its own a-priori box and held-input range) and re-bounded: the sup over a box
    is the max over its pieces, and either bound is valid, so the smaller one is kept. The enclosure's
    looseness in y is linear in the piece width (measured: paper's field at v = 0.6 m/s, the sharpest bends
    of its cycle, 0.44 m/s³ at 4² pieces, 0.11 at 16², 0.08 at 32², float sup 0.012)."""
    if not isinstance(ses, SampledErrorSet):
        raise ValueError(f"sampled_zoh_bound: parameter 'ses' must be a SampledErrorSet, got {type(ses).__name__}")
    if isinstance(refine, (str, bytes)) or not hasattr(refine, "__iter__"):
        raise ValueError(f"sampled_zoh_bound: parameter 'refine' must be a sequence of ints in [2, 8], got {refine!r}")
    refine = tuple(refine)
    for k in refine:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 2 <= k <= 8:
            raise ValueError(f"sampled_zoh_bound: parameter 'refine' must hold ints in [2, 8], got {refine!r}")
    y1, y2 = _check_boxes(y1, y2)

    def bound(a, b):
        t = zoh_terms(field, a, b, ses.region, envelope, float(ses.h), splits=splits, y_splits=y_splits,
                      beta_error=beta_error)
        return np.where(np.isfinite(t["W"]), t["D_a"], np.inf)

    def split(P, k):                                   # k × k pieces per box, box i's at rows i·k² … (i+1)·k² − 1
        c1, c2 = _split_y(ia.Interval(P[0], P[1]), ia.Interval(P[2], P[3]), k)
        return [c1.lo, c1.hi, c2.lo, c2.hi], np.repeat(np.arange(len(P[0])), k * k)

    return _refine_bounds(bound(y1, y2), [y1.lo.copy(), y1.hi.copy(), y2.lo.copy(), y2.hi.copy()], split,
                          lambda P: bound(ia.Interval(P[0], P[1]), ia.Interval(P[2], P[3])), ses.D_max, refine)


def _refine_bounds(D, pieces, split, bound, D_max, rounds):
    """The refinement of S6 and S6-R: each round, the pieces whose bound exceeds D_max are cut (``split(pieces,
    r)`` → (the children's arrays, each child's index among the cut pieces)) and re-bounded (``bound(children)``).
    An owner's bound is the max over its current pieces (every partition's max is a valid bound, and so is the
    smaller of two valid bounds, which is kept). ``D`` (N,): the owners' first bounds, one piece each."""
    own = np.arange(len(D))
    Dp = D.copy()
    for r in rounds:
        fail = Dp > D_max                              # pieces that keep their owner from passing
        if not fail.any():
            break
        children, parent = split([p[fail] for p in pieces], r)
        own = np.concatenate([own[~fail], own[fail][parent]])
        pieces = [np.concatenate([p[~fail], c]) for p, c in zip(pieces, children)]
        Dp = np.concatenate([Dp[~fail], bound(children)])
        box = np.full(len(D), -np.inf)
        np.maximum.at(box, own, Dp)
        D = np.minimum(D, box)
    return D


# ---------------------------------------------------------------------------- S6-R: rotation-equivariant fields
#: [m] width of the radial pieces of :func:`radial_zoh_bound` (a power of two: piece k is exactly [k·δ, (k+1)·δ])
RADIAL_PIECE = 1.0 / 16.0
#: halvings of a radial piece whose bound exceeds D_max (each half with its own a-priori band and held input)
RADIAL_REFINE = 2


def cell_radii(center, y1, y2) -> tuple[np.ndarray, np.ndarray]:
    """The range [r_lo, r_hi] of |y − c| over each box (N,) (outward rounded: r_lo ≤ the true minimum, r_hi ≥
    the true maximum; r_lo = 0 when the box holds c). Domain: finite boxes, ``center`` a finite 2-tuple."""
    y1, y2 = _check_boxes(y1, y2)
    cx, cy = (float(v) for v in center)
    with np.errstate(all="ignore"):
        d2 = ia.sqr(y1 - cx) + ia.sqr(y2 - cy)
        r = ia.sqrt(ia.Interval(np.maximum(d2.lo, 0.0), d2.hi))
    return np.maximum(r.lo, 0.0), r.hi


def _segment(cx, cy, lo, hi):
    """The boxes c + ([lo, hi] × {0}) (outward rounded): the radial segment at angle 0 of the radii [lo, hi]."""
    n = len(lo)
    return ia.Interval(cx) + ia.Interval(lo, hi), ia.Interval(np.full(n, cy), np.full(n, cy))


def _radial_rho(field, cx, cy, a, b, err: ErrorSet, h):
    """ρ (n,) [m] with h·S_r < ρ, S_r ≥ sup |d|y − c|/dt| over the annulus a − ρ ≤ |y − c| ≤ b + ρ and ξ ∈ E(c⁺),
    and the rows where one was found with a − ρ > 0. By equivariance, S_r is the sup of |Ψ1 + e1| on the
    segment at angle 0 (there u = (y − c)/|y − c| = (1, 0) and d|y − c|/dt = u·ẏ = Ψ1 + e1), |e1| ≤ e_box."""
    def speed(rho):
        lo, hi = (a, b) if rho is None else (down(a - rho), up(b + rho))
        s1, s2 = _segment(cx, cy, lo, hi)
        with np.errstate(all="ignore"):
            p1 = field.interval_centered("psi", s1, s2)[0]
            return up(np.maximum(np.abs(p1.lo), np.abs(p1.hi)) + err.e_box)
    rho, ok = _apriori_radius(speed, h, len(a))
    return rho, ok & (down(a - rho) > 0)


def _radial_pieces(field, cx, cy, a, b, ses: SampledErrorSet, k1, k0, splits, beta_error):
    """D̄ (n,) of the radial pieces [a, b] (S6-R): sup|D'| for y(t_k) with |y(t_k) − c| ∈ [a, b]; +inf where
    anything is undefined or the a-priori band reaches the centre."""
    err, h = ses.region, float(ses.h)
    n = len(a)
    if n == 0:
        return np.zeros(0)
    rho, ok = _radial_rho(field, cx, cy, a, b, err, h)
    s1, s2 = _segment(cx, cy, a, b)
    E0, ED0 = _err_box(err, n)
    with np.errstate(all="ignore"):
        bk = beta_box(field, s1, s2, (E0[0], E0[1]), (ED0[0], ED0[1]), k1, k0, splits=splits, prune=err)
    db = ia.Interval(-beta_error, beta_error)
    A1, A2 = bk[0] + db, bk[1] + db
    r1, r2 = _segment(cx, cy, down(a - rho), up(b + rho))
    D, _ = _held_dprime(field, r1, r2, A1, A2, err, k1, k0, splits)
    fin = ok & np.isfinite(A1.lo) & np.isfinite(A1.hi) & np.isfinite(A2.lo) & np.isfinite(A2.hi)
    return np.where(fin & np.isfinite(D), D, np.inf)


def radial_zoh_bound(field, r_lo, r_hi, ses: SampledErrorSet, envelope, splits: int = 2, beta_error: float = 0.0,
                     piece: float = RADIAL_PIECE, refine: int = RADIAL_REFINE) -> np.ndarray:
    """D̄ (N,) [m/s³] of S6 for the cells whose radii |y − c| about the field's rotation centre c span
    [r_lo[i], r_hi[i]] (:func:`cell_radii`), +inf where not applicable. Same claim as :func:`sampled_zoh_bound`
    (D̄ ≥ sup|D'| over a held period from the cell), by **S6-R**:

    Let Ψ be equivariant about c (:meth:`followset.fields.VectorField.rotation_center`: Ψ(c + Rp) = RΨ(c + p)
    for every rotation R). Rotating a held period's motion about c (y ↦ c + R(y − c), ξ ↦ Rξ, the heading
    z5 ↦ z5 + angle) gives a held period of the same field with the same held input a_k (a1, a2 are
    components in the heading frame, the same in every rotated frame) and D' ↦ R·D', so |D'| depends on y only
    through |y − c|. E(c⁺) is rotation invariant (V(Rξ) = V(ξ) by the ⊗I₂ structure), hence so is the set of held
    inputs β({|y − c| ∈ [a, b]} × E(c⁺)), which therefore equals β over the radial segment at angle 0. So for
    y(t_k) with |y(t_k) − c| ∈ [a, b] (a radial piece) and t in the period: rotating the motion so that y(t)
    lies at angle 0, |D'(t)| ≤ sup|D'| over the segment {c + (ρ, 0) : ρ ∈ [a − ρ_r, b + ρ_r]} × E(c⁺) × the held
    inputs of the segment [a, b], as long as |y(t) − c| stays in [a − ρ_r, b + ρ_r]. It does (first exit): the
    radius moves at |d|y − c|/dt| ≤ S_r, the sup of |Ψ1 + e1| on that segment (:func:`_radial_rho`), and
    h·S_r < ρ_r; a − ρ_r > 0 is required (the motion stays off the centre). A cell's D̄ is the max over the
    pieces of the fixed grid [k·piece, (k+1)·piece] that meet [r_lo, r_hi] (every start radius is in one), so
    the same piece always gets the same bound (certify and verify agree whatever cells they ask about).

    The gain over the box route: a cell's bound no longer pays for its tangential extent nor for the
    tangential motion over the period (both are free by symmetry), only for the radial ones. ``refine``:
    pieces whose bound exceeds ``ses.D_max`` are halved (each half with its own band and held input, the
    smaller of the two valid bounds kept), ``refine`` times. ``piece``: a power of two [m]."""
    if not isinstance(ses, SampledErrorSet):
        raise ValueError(f"radial_zoh_bound: parameter 'ses' must be a SampledErrorSet, got {type(ses).__name__}")
    center = field.rotation_center()
    if center is None:
        raise ValueError(f"radial_zoh_bound: parameter 'field' ({type(field).__name__}) is not rotation-equivariant "
                         f"(rotation_center() is None); use sampled_zoh_bound")
    if isinstance(piece, bool) or not isinstance(piece, float) or not (piece > 0 and math.frexp(piece)[0] == 0.5):
        raise ValueError(f"radial_zoh_bound: parameter 'piece' must be a power of two [m], got {piece!r}")
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) or not 0 <= refine <= 6:
        raise ValueError(f"radial_zoh_bound: parameter 'refine' must be an int in [0, 6], got {refine!r}")
    r_lo, r_hi = np.asarray(r_lo, float), np.asarray(r_hi, float)
    if r_lo.shape != r_hi.shape or r_lo.ndim != 1:
        raise ValueError(f"radial_zoh_bound: parameters 'r_lo', 'r_hi' must be 1-D of one shape, got {r_lo.shape}, "
                         f"{r_hi.shape}")
    if not (np.all(np.isfinite(r_lo)) and np.all(np.isfinite(r_hi)) and np.all((0 <= r_lo) & (r_lo <= r_hi))):
        raise ValueError("radial_zoh_bound: parameters 'r_lo', 'r_hi' must be finite with 0 <= r_lo <= r_hi")
    splits = _check_splits(splits)
    beta_error = _check_beta_error(beta_error)
    _envelope_values(envelope)                       # checks it
    k1, k0 = _gains_of(ses.region, envelope)
    cx, cy = (float(v) for v in center)
    if len(r_lo) == 0:
        return np.zeros(0)
    k_lo = np.floor(r_lo / piece).astype(np.int64)
    k_hi = np.floor(r_hi / piece).astype(np.int64)
    n0 = k_hi - k_lo + 1
    o0 = np.concatenate([[0], np.cumsum(n0)[:-1]])
    keys = np.unique(np.repeat(k_lo - o0, n0) + np.arange(int(n0.sum())))
    a = keys * piece
    b = (keys + 1) * piece
    def halve(P, _):                                   # exact midpoints: the ends are multiples of a power of two
        m = 0.5 * (P[0] + P[1])
        return [np.concatenate([P[0], m]), np.concatenate([m, P[1]])], np.tile(np.arange(len(m)), 2)

    def bound(P):
        return _radial_pieces(field, cx, cy, P[0], P[1], ses, k1, k0, splits, beta_error)
    D = _refine_bounds(bound([a, b]), [a, b], halve, bound, ses.D_max, range(refine))
    # each cell: the max over its own run of pieces keys[start:stop] (runs of cells overlap, so gather them)
    start = np.searchsorted(keys, k_lo)
    count = np.searchsorted(keys, k_hi) + 1 - start
    offsets = np.concatenate([[0], np.cumsum(count)[:-1]])
    idx = np.repeat(start - offsets, count) + np.arange(int(count.sum()))
    return np.maximum.reduceat(D[idx], offsets)
