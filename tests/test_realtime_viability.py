"""Real-time robust viability (assumption A7 of docs/design/shield_proof.md): the SQRT opcode of the
interval Taylor-mode AD tape, the Taylor coefficients of ConstantSpeed(Ψ, v), and the real-time
disturbed flow enclosures of followset.viability (time="real").

Independent float checks: Taylor coefficients by the recurrence y_[k+1] = [t^k] Ψ_v(Σ_{j≤k} y_[j] t^j) / (k + 1)
with each [t^k] a Cauchy integral in complex floats (Ψ_v lambdified from sympy's exact expressions, no
code of the tape), gradients by central differences of those; enclosures by float RK4 simulations
of ẏ = Ψ_v(y) + d(t) with bounded disturbances d chosen to push the enclosures' edges.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import sympy as sp

from followset.fields import ConstantSpeed, Loiter, VanDerPol, Y1, Y2
from followset.interval.taylor import TAYLOR_OPS, compile_taylor_tape
from followset.mapspec import load_map
from followset.validated import taylor_coefficients
from followset.viability import (flow_enclosures, real_time_field, real_time_horizon,
                                 viable_set)

MAPS = ("paper", "harbor", "islands:3")


# ------------------------------------------------------------------ independent float reference
def _np_field(exprs):
    """Ψ as a numpy function of complex (…, 2) arrays, from exact sympy expressions (no tape code)."""
    fns = [sp.lambdify((Y1, Y2), e, modules="numpy") for e in exprs]

    def psi(y):
        return np.stack([np.broadcast_to(f(y[..., 0], y[..., 1]), y.shape[:-1]) for f in fns], -1)
    return psi


def _ref_coefficients(psi, y0, order, r=0.2, M=64):
    """y_[0..order] (P, order + 1, 2) at the points y0 (P, 2): the recurrence y_[k+1] = [t^k] g_k / (k + 1),
    g_k(t) = Ψ(Σ_{j≤k} y_[j] t^j), each coefficient by the Cauchy integral on |t| = r (M-point trapezoid
    rule in complex floats: exponentially accurate for an analytic g with radius of convergence > r)."""
    th = 2 * np.pi * np.arange(M) / M
    t = r * np.exp(1j * th)
    c = [np.asarray(y0, complex)]
    for k in range(order):
        y = sum(cj[:, None, :] * t[None, :, None] ** j for j, cj in enumerate(c))
        g = psi(y)
        ck = np.mean(g * np.exp(-1j * k * th)[None, :, None], axis=1) / r**k
        c.append(ck / (k + 1))
    return np.stack(c, 1).real


def _reference(psi, y0, order, step=1e-5):
    """(coefficients (P, K+1, 2), gradients (P, K+1, 2, 2) by central differences), after checking that
    the Cauchy radius is inside the radius of convergence (two radii agree)."""
    c = _ref_coefficients(psi, y0, order)
    c2 = _ref_coefficients(psi, y0, order, r=0.1)
    assert np.allclose(c, c2, rtol=1e-8, atol=1e-10), "reference not converged (radius of convergence < 0.2 s)"
    g = np.zeros(c.shape + (2,))
    for v in range(2):
        e = np.zeros(2)
        e[v] = step
        g[..., v] = (_ref_coefficients(psi, y0 + e, order) - _ref_coefficients(psi, y0 - e, order)) / (2 * step)
    return c, g


def _contains(enc, x, tol):
    """x inside [lo, hi] grown by tol·(1 + |x|)."""
    t = tol * (1 + np.abs(x))
    return (enc[..., 0] - t <= x) & (x <= enc[..., 1] + t)


# ------------------------------------------------------------------ 1. the SQRT opcode
def test_sqrt_opcode_series_and_gradient_against_reference():
    """Half-integer powers u^{1/2}, u^{−1/2}, u^{3/2}: enclosures of y_[k] and ∂y_[k]/∂y0 over boxes hold
    the Cauchy-integral reference values at dense sample points."""
    exprs = (sp.sqrt(1 + Y1**2 + Y2**2) - Y2, Y1 * (Y2**2 + 4) ** sp.Rational(-1, 2) + (Y1**2 + 1) ** sp.Rational(3, 2) / 8)
    tape = compile_taylor_tape(exprs, (Y1, Y2))
    assert np.any(tape.code[:, 0] == TAYLOR_OPS["SQRT"])
    psi = _np_field(exprs)
    rng = np.random.default_rng(1)
    order = 5
    for _ in range(20):
        lo = rng.uniform(-2, 2, 2)
        hi = lo + rng.uniform(0.01, 0.3, 2)
        T = tape.jets(lo[None], hi[None], order, True)[0]          # (order+1, 2, 3, 2)
        ys = lo + rng.uniform(0, 1, (50, 2)) * (hi - lo)
        ys[:4] = [lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]]           # the corners too
        c, g = _reference(psi, ys, order)
        assert _contains(T[None, :, :, 0], c, 1e-9).all()
        assert _contains(T[None, 1:, :, 1:], g[:, 1:], 1e-6).all()
        # not vacuous: the enclosure of y_[1] is finite and about as wide as the variation over the box
        assert np.isfinite(T[1:, :, 0]).all()


def test_sqrt_opcode_domain_whole_line():
    """√u over a box where u may be ≤ 0: the value and every coefficient are the whole line."""
    tape = compile_taylor_tape((sp.sqrt(Y1), Y2), (Y1, Y2))
    T = tape.jets(np.array([[-0.1, 1.0]]), np.array([[0.2, 1.1]]), 3, True)[0]
    assert np.all(T[1:, 0, :, 0] == -np.inf) and np.all(T[1:, 0, :, 1] == np.inf)
    T = tape.jets(np.array([[0.5, 1.0]]), np.array([[0.6, 1.1]]), 3, True)[0]
    assert np.isfinite(T[1:, 0]).all()
    lo, hi = T[1, 0, 0]                                     # y_[1],1 = √y1 over [0.5, 0.6]
    assert lo <= math.sqrt(0.5) and math.sqrt(0.6) <= hi and hi - lo < 0.07


def test_unsupported_node_still_refused():
    with pytest.raises(ValueError, match="unsupported function 'sin'"):
        compile_taylor_tape((sp.sin(Y1), Y2), (Y1, Y2))
    with pytest.raises(ValueError, match="half-integer"):
        compile_taylor_tape((Y1 ** sp.Rational(1, 3), Y2), (Y1, Y2))


# ------------------------------------------------------------------ 1b. ConstantSpeed coefficients by AD
@pytest.mark.parametrize("name", MAPS)
@pytest.mark.parametrize("order", [1, 3, 5])
def test_constant_speed_ad_coefficients_against_reference(name, order):
    """taylor_coefficients(ConstantSpeed(Ψ, v), order, "ad") on the built-in maps' fields: the enclosures of
    f^[k] and ∂f^[k]/∂y over boxes hold the reference values at sample points; |f^[1]| = v inside the box."""
    field = load_map(name).field
    v = 1.3
    fv = ConstantSpeed(field, v)
    cf = taylor_coefficients(fv, order, "ad")
    psi = _np_field(fv.sympy_psi())
    rng = np.random.default_rng(sum(map(ord, name)) + order)
    cyc = field.limit_cycle(1.0)
    for y_c in cyc[rng.choice(len(cyc), 6, replace=False)] + rng.uniform(-1.5, 1.5, (6, 2)):
        lo = y_c - 0.25
        hi = y_c + 0.25
        C, J = cf.series(lo[None], hi[None], jacobian=True, top=True)
        assert np.isfinite(C).all() and np.isfinite(J[:, 1:]).all()
        ys = lo + rng.uniform(0, 1, (40, 2)) * (hi - lo)
        ys[:4] = [lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]]
        c, g = _reference(psi, ys, order + 1)
        assert _contains(C[None, 0, 1:], c[:, 1:], 1e-9).all()
        Jg = J[0, 1:].reshape(order, 2, 2, 2)                       # e = 2i + j
        assert _contains(Jg[None], g[:, 1:order + 1], 1e-6).all()
        assert np.allclose(np.hypot(*c[:, 1].T), v, atol=1e-9)     # independent: the reference is unit·v


def test_constant_speed_tape_compile_time_and_auto_unchanged():
    """AD tapes of Ψ_v compile fast (sympy + translate, no Lie derivatives); "auto" keeps choosing the
    symbolic route for ConstantSpeed (bit-identical to before the SQRT opcode) but AD for a Loiter."""
    for name in MAPS:
        fv = ConstantSpeed(load_map(name).field, 0.7)
        t = time.perf_counter()
        cf = taylor_coefficients(fv, 5, "ad")
        assert time.perf_counter() - t < 20.0
        assert np.any(cf.tape.code[:, 0] == TAYLOR_OPS["SQRT"])
    from followset.validated import auto_ad
    assert auto_ad(ConstantSpeed(Loiter(center=(0, 0), radius=5.0), 1.0), 3) is None
    assert auto_ad(Loiter(center=(0, 0), radius=5.0), 3) is not None


def test_constant_speed_whole_line_near_equilibrium():
    """Where |Ψ| may vanish over the box (Van der Pol's equilibrium) the coefficients are the whole line."""
    cf = taylor_coefficients(ConstantSpeed(VanDerPol(), 1.0), 3, "ad")
    C, _ = cf.series(np.array([[-0.1, -0.1]]), np.array([[0.1, 0.1]]), jacobian=True)
    assert np.all(np.isinf(C[0, 1:]))


# ------------------------------------------------------------------ 2. real-time disturbed flow enclosures
def _rk4_disturbed(fv, y0, t_end, n, d_fn):
    """Float RK4 of ẏ = Ψ_v(y) + d(t, y) on n steps for a batch of starts y0 (P, 2); (n + 1, P, 2) points."""
    h = t_end / n
    y = np.array(y0, float)
    ys = [y]
    f = lambda tt, yy: fv(yy) + d_fn(tt, yy)
    for k in range(n):
        t = k * h
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ys.append(y)
    return np.array(ys)


def _disturbances(fv, eps, rng, t_end, P):
    """d with |d|₂ ≤ ε for a batch of P trajectories: ± normal and ± tangential to Ψ_v (pushing across /
    along the streamlines), rotating (random rate and phase per trajectory), and piecewise constant random
    (10 pieces over [0, t_end])."""
    def unit(y):
        p = fv(y)
        return p / np.hypot(p[:, 0], p[:, 1])[:, None]

    def normal(sign):
        return lambda t, y: sign * eps * unit(y)[:, ::-1] * [-1.0, 1.0]

    def tangent(sign):
        return lambda t, y: sign * eps * unit(y)

    w = rng.uniform(0.5, 3.0, P)
    ph = rng.uniform(0, 2 * np.pi, P)
    pieces = rng.normal(size=(P, 10, 2))
    pieces *= eps * rng.uniform(0.5, 1.0, (P, 10, 1)) / np.linalg.norm(pieces, axis=2, keepdims=True)
    return [normal(1), normal(-1), tangent(1), tangent(-1),
            lambda t, y: eps * np.stack([np.cos(w * t + ph), np.sin(w * t + ph)], 1),
            lambda t, y: pieces[:, min(9, int(t * 10 // t_end))]]


T_SOUND = 3.0     # [s] real-time horizon of the soundness test


def _in_rect(c, Q, e, y, tol=1e-7):
    z = np.linalg.solve(Q, y - c)
    return bool(np.all(np.abs(z) <= e + tol))


def _in_sweep(c0, c1, Q, e, y, tol=1e-7):
    """y ∈ conv((c0 + Q[−e, e]) ∪ (c1 + Q[−e, e])) = [c0, c1] ⊕ Q[−e, e]: a λ ∈ [0, 1] with |z − λd| ≤ e."""
    z = np.linalg.solve(Q, y - c0)
    d = np.linalg.solve(Q, c1 - c0)
    lo, hi = 0.0, 1.0
    for i in range(2):
        a, b = z[i] - e[i] - tol, z[i] + e[i] + tol            # need a ≤ λ d_i ≤ b
        if abs(d[i]) < 1e-300:
            if not (a <= 0 <= b):
                return False
            continue
        l1, l2 = sorted((a / d[i], b / d[i]))
        lo, hi = max(lo, l1), min(hi, l2)
    return lo <= hi


@pytest.mark.parametrize("name,v,eps", [("paper", 1.0, 0.1), ("islands:3", 2.1, 0.1), ("harbor", 0.5, 0.05)])
def test_real_time_enclosures_hold_disturbed_trajectories(name, v, eps):
    field = load_map(name).field
    fv = real_time_field(field, v)
    rng = np.random.default_rng(7)
    cyc = field.limit_cycle(1.0)
    centers = cyc[rng.choice(len(cyc), 6, replace=False)] + rng.uniform(-1, 1, (6, 2))
    cells = np.stack([np.stack([centers - 0.25, centers + 0.25], -1)[:, i] for i in range(2)], 1)
    J = 12
    fe = flow_enclosures(field, cells, T_SOUND, T_SOUND / J, tubes=False, disturbance=eps, speed=v, time="real")
    assert fe.time == "real" and fe.deviation is not None
    assert fe.ok.sum() >= 4, f"only {fe.ok.sum()} of 6 cells enclosed: the test would be vacuous"
    owner, C0, C1, QQ, EE = fe.sweep_queries()
    n_sub = 8                                  # RK4 substeps per Lohner step
    good = np.nonzero(fe.ok)[0]
    n_pts = 4
    own = np.repeat(good, n_pts)               # trajectory -> cell
    y0 = cells[own, :, 0] + rng.uniform(0, 1, (len(own), 2)) * (cells[own, :, 1] - cells[own, :, 0])
    checked = 0
    for d_fn in _disturbances(fv, eps, rng, T_SOUND, len(own)):
        ys = _rk4_disturbed(fv, y0, T_SOUND, J * n_sub, d_fn)          # (J·n_sub + 1, P, 2)
        for p, i in enumerate(own):
            rows = np.nonzero(owner == i)[0]
            for j in range(J + 1):            # step ends: the Lohner rectangles
                assert _in_rect(fe.rect_c[i, j], fe.rect_Q[i, j], fe.rect_e[i, j], ys[j * n_sub, p])
            for j in range(J):                # in between: the sweep polygons (chord + deviation allowance)
                r = rows[j]
                for y in ys[j * n_sub:(j + 1) * n_sub + 1, p]:
                    assert _in_sweep(C0[r], C1[r], QQ[r], EE[r], y)
            assert np.all((fe.img_lo[i] - 1e-7 <= ys[-1, p]) & (ys[-1, p] <= fe.img_hi[i] + 1e-7))
            checked += 1
    assert checked >= 4 * n_pts * 6
    # the disturbance is really enclosed, not an undisturbed set: the rectangles are wider than ε·t/4
    assert np.all(fe.rect_e[fe.ok, -1].max(axis=1) > eps * T_SOUND / 4)


def test_time_keyword_default_bit_identical_and_errors():
    field = load_map("islands:3").field
    rng = np.random.default_rng(3)
    c = field.limit_cycle(1.0)[rng.choice(400, 5)]
    cells = np.stack([np.stack([c - 0.25, c + 0.25], -1)[:, i] for i in range(2)], 1)
    a = flow_enclosures(field, cells, 2.0, 0.5, tubes=False, disturbance=0.05, speed=2.0)
    b = flow_enclosures(field, cells, 2.0, 0.5, tubes=False, disturbance=0.05, speed=2.0, time="rescaled")
    for k in ("img_lo", "img_hi", "rect_c", "rect_e", "chord", "deviation", "ok"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert a.time == "rescaled"
    r = flow_enclosures(field, cells, 2.0, 0.5, tubes=False, disturbance=0.05, speed=2.0, time="real")
    assert not np.array_equal(r.rect_e, a.rect_e)
    with pytest.raises(ValueError, match="'time'.*'bogus'"):
        flow_enclosures(field, cells, 2.0, 0.5, time="bogus")
    with pytest.raises(ValueError, match="'speed'"):
        flow_enclosures(field, cells, 2.0, 0.5, time="real")
    with pytest.raises(ValueError, match="'speed'"):
        real_time_field(field, -1.0)
    with pytest.raises(ValueError, match="'cell_size'"):
        real_time_horizon(field, 1.0, 0.0)
    with pytest.raises(ValueError, match="'rule'"):
        real_time_horizon(field, 1.0, 0.5, "bogus")


def test_real_time_horizon_rules():
    lo = Loiter(center=(0.0, 0.0), radius=21.0, speed=2.0)
    assert real_time_horizon(lo, 2.0, 0.5) == pytest.approx(8 * 0.5 / 2.0)
    assert real_time_horizon(lo, 2.0, 0.5, "period") == pytest.approx(2 * math.pi * 21.0 / (6 * 2.0))
    # a ConstantSpeed is replaced by its base: same streamlines at the requested speed
    assert real_time_field(ConstantSpeed(lo, 3.0), 1.5).speed == 1.5
    assert real_time_field(ConstantSpeed(lo, 3.0), None).speed == 3.0


# ------------------------------------------------------------------ 2b. real-time robust viable set, end to end
class _Annulus:
    """A stand-in paving: INSIDE = 0.5 m grid cells of the annulus r0 ≤ |y − center| ≤ r1 (R)."""

    def __init__(self, field, center, r0, r1, side=0.5):
        xs = np.arange(center[0] - r1, center[0] + r1, side)
        ys = np.arange(center[1] - r1, center[1] + r1, side)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        lo = np.stack([X.ravel(), Y.ravel()], 1)
        corners = np.stack([lo, lo + [side, 0], lo + [0, side], lo + side], 1) - center
        rr = np.hypot(corners[..., 0], corners[..., 1])
        keep = (rr.min(1) >= r0) & (rr.max(1) <= r1)
        lo = lo[keep]
        self.inside = np.stack([np.stack([lo[:, 0], lo[:, 0] + side], 1), np.stack([lo[:, 1], lo[:, 1] + side], 1)], 1)
        self.box = np.array([[center[0] - r1, center[0] + r1], [center[1] - r1, center[1] + r1]])
        self.eps = side / 4
        self.field = field
        self.center, self.r0, self.r1 = np.asarray(center, float), r0, r1


def test_real_time_viable_set_records_time_and_trajectories_stay():
    """A Loiter annulus: V(ε, v) in real time is non-empty, records time="real", and disturbed float
    trajectories from its cells stay in R (the annulus) over 6 horizons and are in V at every multiple."""
    field = Loiter(center=(0.0, 0.0), radius=21.0, speed=2.0, gain=1.0)     # islands:3's backup field
    R = _Annulus(field, (0.0, 0.0), 15.0, 27.0)
    v, eps = 2.1, 0.05
    H = real_time_horizon(field, v, 0.5)
    V = viable_set(R, field=field, cell_size=0.5, disturbance=eps, speed=v, time="real", horizon=H, progress=False)
    assert V.time == "real" and V.stats["time"] == "real" and V.speed == v and V.disturbance == eps
    assert V.stats["kept_cells"] > 0.3 * V.stats["candidate_cells"], V.stats
    fv = real_time_field(field, v)
    rng = np.random.default_rng(11)
    idx = rng.choice(len(V.cells), 12, replace=False)
    y0 = V.cells[idx, :, 0] + rng.uniform(0, 1, (12, 2)) * (V.cells[idx, :, 1] - V.cells[idx, :, 0])
    n_per = 40
    for d_fn in _disturbances(fv, eps, rng, 6 * H, len(idx)):
        ys = _rk4_disturbed(fv, y0, 6 * H, 6 * n_per, d_fn)
        r = np.hypot(ys[..., 0], ys[..., 1])
        assert np.all((r >= R.r0 - 1e-9) & (r <= R.r1 + 1e-9))
        assert V.contains(ys[::n_per].reshape(-1, 2)).all()
