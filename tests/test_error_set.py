"""followset.error_set: the exact ellipsoid, the error set E, and the interval enclosures (β, A4, ZOH bound),
each checked against an independent float computation (dense samples, float simulations)."""

import json
import math
from fractions import Fraction

import numpy as np
import pytest

from followset import Loiter, TrackingController, model
from followset import interval as ia
from followset.error_set import (E_MARGIN, Ellipsoid, EllipsoidError, ErrorSet, actuator_feasible, beta_box,
                                 check_ellipsoid, design_ellipsoid, error_set, flat_box, zoh_bound)
from trailer_env.config import ActionLimits
from trailer_env.kernels import envelope_row

K1, K0 = 2.0, 1.0
FIELD = Loiter(center=(0.0, 0.0), radius=8.0, speed=1.5)     # constant speed 1.5 m/s on its circle
LIMITS = ActionLimits()


@pytest.fixture(scope="module")
def ell():
    return design_ellipsoid(K1, K0)


@pytest.fixture(scope="module")
def err(ell):
    return error_set(ell, 0.1)


def ring_cells(n, radius=8.0, width=0.5, rng=None):
    """n boxes of side ``width`` [m] with a corner near the circle of ``radius`` (where the Loiter has speed ≈ 1.5)."""
    rng = np.random.default_rng(0) if rng is None else rng
    th = rng.uniform(0, 2 * np.pi, n)
    lo = np.stack([radius * np.cos(th), radius * np.sin(th)], 1) - width / 2
    return ia.Interval(lo[:, 0], lo[:, 0] + width), ia.Interval(lo[:, 1], lo[:, 1] + width)


def flat_state(field, y, e, ed):
    """z (N, 6) with ẏ = Ψ(y) + e, ÿ = JΨ·ẏ + ė (floats, independent of the interval code)."""
    yd = field(y) + e
    ydd = np.einsum("nij,nj->ni", field.jacobian(y), yd) + ed
    z3 = np.linalg.norm(yd, axis=1)
    w = yd / z3[:, None]
    wp = np.stack([-w[:, 1], w[:, 0]], 1)
    return np.stack([y[:, 0], y[:, 1], z3, (w * ydd).sum(1), np.arctan2(yd[:, 1], yd[:, 0]),
                     (wp * ydd).sum(1) / z3], 1)


def sample_in_E(err, n, rng, level=1.0):
    """n points ξ = (e, ė) with V(ξ) ≤ level·c (random directions, random radii)."""
    u = rng.normal(size=(n, 4))
    u /= np.sqrt(err.V(u[:, :2], u[:, 2:]))[:, None]
    u *= np.sqrt(err.c_float * level) * rng.uniform(0, 1, n)[:, None] ** 0.25
    return u[:, :2], u[:, 2:]


# ------------------------------------------------------------------------------------ the exact ellipsoid
def test_design_ellipsoid_is_exact_and_near_the_design(ell):
    assert all(isinstance(x, Fraction) for x in (ell.alpha, *ell.q, *ell.P, ell.kappa))
    assert check_ellipsoid(ell, K1, K0) is ell
    # the Lyapunov identity, recomputed here in Fractions from the definition (A_c + α/2 I)ᵀP + P(...) = −Q
    a = ell.alpha / 2
    A = [[a, Fraction(1)], [-Fraction(K0), a - Fraction(K1)]]
    P = [[ell.P[0], ell.P[1]], [ell.P[1], ell.P[2]]]
    Q = [[ell.q[0], 0], [0, ell.q[1]]]
    for i in range(2):
        for j in range(2):
            assert sum(A[k][i] * P[k][j] + P[i][k] * A[k][j] for k in range(2)) == -Q[i][j]
    assert ell.kappa * ell.alpha >= ell.P[1] ** 2 / ell.q[0] + ell.P[2] ** 2 / ell.q[1]
    # design §3.2: α ≈ 0.30, γ_e ≈ 1.389, γ_ė ≈ 1.835 on the float grid; L1 lower bounds 1 and 2/e
    assert 0.2 <= ell.alpha <= 0.4
    assert 1.0 <= ell.gamma_e <= 1.40
    assert 2 / math.e <= ell.gamma_ed <= 2.0
    # rounded up, not to nearest: the float squared is >= the exact square, and one ulp less is not
    for g, g2 in ((ell.gamma_e, ell.gamma_e_sq), (ell.gamma_ed, ell.gamma_ed_sq)):
        assert Fraction(g) ** 2 >= g2 > Fraction(math.nextafter(g, 0)) ** 2


@pytest.mark.parametrize("tamper, match", [
    (lambda e: Ellipsoid(e.k1, e.k0, e.alpha, e.q, (e.P[0] + Fraction(1, 10**12), e.P[1], e.P[2]), e.kappa),
     "Lyapunov"),
    (lambda e: Ellipsoid(e.k1, e.k0, e.alpha, e.q, e.P, e.kappa - Fraction(1, 10**12)), "S-procedure"),
    (lambda e: Ellipsoid(e.k1, e.k0, e.alpha + Fraction(1, 10**9), e.q, e.P, e.kappa), "Lyapunov"),
    (lambda e: Ellipsoid(e.k1, e.k0, e.alpha, e.q, (e.P[0], e.P[1], float(e.P[2])), e.kappa), "Fraction"),
    (lambda e: Ellipsoid(e.k1, e.k0, e.alpha, e.q, (-e.P[0], e.P[1], e.P[2]), e.kappa), "positive definite"),
])
def test_tampered_ellipsoid_fails_the_check(ell, tamper, match):
    with pytest.raises(EllipsoidError, match=match):
        check_ellipsoid(tamper(ell), K1, K0)


def test_ellipsoid_for_other_gains_is_refused(ell):
    with pytest.raises(EllipsoidError, match="gains"):
        check_ellipsoid(ell, 2.0, 1.5)
    soft = design_ellipsoid(1.0, 0.25)
    assert check_ellipsoid(soft, 1.0, 0.25) is soft
    with pytest.raises(ValueError, match="k1"):
        design_ellipsoid(float("nan"), 1.0)


def test_gammas_against_boundary_samples(ell, err):
    rng = np.random.default_rng(1)
    u = rng.normal(size=(400_000, 4))
    u *= np.sqrt(err.c_float / err.V(u[:, :2], u[:, 2:]))[:, None]          # V = c: on ∂E
    e_n, ed_n = np.linalg.norm(u[:, :2], axis=1), np.linalg.norm(u[:, 2:], axis=1)
    assert e_n.max() <= err.e_max * (1 + 1e-12)
    assert ed_n.max() <= err.ed_max * (1 + 1e-12)
    assert e_n.max() >= 0.97 * err.e_max and ed_n.max() >= 0.97 * err.ed_max      # the bounds are attained
    assert err.ed_box >= err.ed_max and err.e_box >= err.e_max
    # γ's meaning: |e| ≤ γ_e·W_max on E
    assert err.e_max <= ell.gamma_e * err.W_max * (1 + 1e-12)
    assert abs(err.W_max - 0.1 / ell.gamma_e) <= 1e-12


def test_error_set_exact_fields_and_json(err):
    el = err.ellipsoid
    assert err.c == err.r**2 / el.Pinv11
    assert el.kappa * Fraction(err.W_max) ** 2 <= err.c < el.kappa * Fraction(math.nextafter(err.W_max, 1)) ** 2
    d = json.loads(json.dumps(err.to_dict()))
    assert ErrorSet.from_dict(d) == err
    bad = [dict(d, W_max=d["W_max"] * 1.001), dict(d, extra=1), {k: v for k, v in d.items() if k != "c"},
           dict(d, kappa="1/1"), dict(d, P=[d["P"][0], d["P"][1], "1e5"]), dict(d, e_max=True),
           dict(d, format="followset.error_set/0")]
    for b in bad:
        with pytest.raises(EllipsoidError):
            ErrorSet.from_dict(b)
    with pytest.raises(ValueError, match="'r'"):
        error_set(el, -0.1)


# ------------------------------------------------------------------------------------ invariance of E
def _simulate_linear(err, xi0, w_of, t_end=12.0, dt=2e-3):
    """RK4 of ξ̇ = (A_c⊗I)ξ + (b⊗I)w with w held over each dt (w_of(ξ) at the step start); max_t V/c."""
    def f(x, w):
        e, ed = x[:, :2], x[:, 2:]
        return np.concatenate([ed, -K0 * e - K1 * ed + w], 1)
    x = xi0.copy()
    worst = err.V(x[:, :2], x[:, 2:]) / err.c_float
    for _ in range(int(t_end / dt)):
        w = w_of(x)
        k1 = f(x, w)
        k2 = f(x + dt / 2 * k1, w)
        k3 = f(x + dt / 2 * k2, w)
        k4 = f(x + dt * k3, w)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        worst = np.maximum(worst, err.V(x[:, :2], x[:, 2:]) / err.c_float)
    return worst


@pytest.mark.parametrize("W_factor, expect_inside", [(1.0, True), (1.6, False)])
def test_E_invariant_for_w_up_to_W_max(err, W_factor, expect_inside):
    rng = np.random.default_rng(2)
    n = 96
    u = rng.normal(size=(n, 4))
    xi0 = u * np.sqrt(err.c_float / err.V(u[:, :2], u[:, 2:]))[:, None]     # on ∂E
    W = W_factor * err.W_max
    P12, P22 = err.P12, err.P22
    state = {"k": 0, "w": None}

    def w_of(x):
        # half the rows adversarial (w along ∂V/∂ė = 2(P12 e + P22 ė): the steepest ascent of V), half random
        # piecewise constant (new direction and size every 0.25 s)
        g = P12 * x[:, :2] + P22 * x[:, 2:]
        adv = W * g / np.maximum(np.linalg.norm(g, axis=1), 1e-300)[:, None]
        if state["k"] % 125 == 0:
            r = rng.normal(size=(n, 2))
            state["w"] = W * rng.uniform(0, 1, n)[:, None] * r / np.linalg.norm(r, axis=1)[:, None]
        state["k"] += 1
        return np.where((np.arange(n) % 2 == 0)[:, None], adv, state["w"])

    worst = _simulate_linear(err, xi0, w_of)
    if expect_inside:
        assert worst.max() <= 1 + 1e-9
    else:                                  # the same test fails when |w| exceeds W_max: the test can fail
        assert worst[::2].max() > 1.01


# ------------------------------------------------------------------------------------ enclosures of z and β
@pytest.mark.parametrize("splits", [1, 2])
def test_flat_box_and_beta_box_enclose_float_samples(err, splits):
    rng = np.random.default_rng(3)
    y1, y2 = ring_cells(12, rng=rng)
    r, rd = err.e_box, err.ed_box
    fb = flat_box(FIELD, y1, y2, (r, r), (rd, rd), splits=splits)
    b1, b2 = beta_box(FIELD, y1, y2, (r, r), (rd, rd), K1, K0, splits=splits)
    ctrl = TrackingController(FIELD, k1=K1, k0=K0)
    m = 400
    for i in range(len(y1)):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], m), rng.uniform(y2.lo[i], y2.hi[i], m)], 1)
        y[:4] = [[y1.lo[i], y2.lo[i]], [y1.hi[i], y2.hi[i]], [y1.lo[i], y2.hi[i]], [y1.hi[i], y2.lo[i]]]
        e = rng.uniform(-r, r, (m, 2))
        ed = rng.uniform(-rd, rd, (m, 2))
        e[4:20] = np.sign(e[4:20]) * r                     # box corners too
        ed[4:20] = np.sign(ed[4:20]) * rd
        z = flat_state(FIELD, y, e, ed)
        a, sing = ctrl(z)
        assert not sing.any()
        ee, eed = ctrl.errors(z)                            # β's own (e, ė) are the sampled ones
        assert np.allclose(ee, e, atol=1e-12) and np.allclose(eed, ed, atol=1e-12)
        for key, vals in (("z3", z[:, 2]), ("z4", z[:, 3]), ("z6", z[:, 5]), ("cos", np.cos(z[:, 4])),
                          ("sin", np.sin(z[:, 4]))):
            assert np.all(fb[key][i].contains(vals)), key
        assert np.all(b1[i].contains(a[:, 0])) and np.all(b2[i].contains(a[:, 1]))
    # not vacuous: finite and of the order of the sampled spread
    assert np.all(np.isfinite(b1.lo)) and np.all(b1.hi - b1.lo < 2.0)


def test_splits_and_pruning_tighten(err):
    y1, y2 = ring_cells(6, rng=np.random.default_rng(4))
    r, rd = err.e_box, err.ed_box
    w = [beta_box(FIELD, y1, y2, (r, r), (rd, rd), splits=s, prune=p)[0] for s, p in ((1, None), (3, None),
                                                                                          (3, err))]
    width = [x.hi - x.lo for x in w]
    assert np.all(width[1] <= width[0]) and np.all(width[2] <= width[1])
    assert np.all(width[2] < 0.9 * width[0])


def test_beta_box_unbounded_where_the_speed_may_vanish():
    y1, y2 = ia.Interval(np.array([-0.25])), ia.Interval(np.array([-0.25]))        # Ψ(0) = 0 (Loiter centre)
    y1, y2 = ia.Interval(y1.lo, y1.lo + 0.5), ia.Interval(y2.lo, y2.lo + 0.5)
    b1, b2 = beta_box(FIELD, y1, y2, (0.1, 0.1), (0.1, 0.1))
    assert not (np.isfinite(b1.lo[0]) and np.isfinite(b2.hi[0]))


# ------------------------------------------------------------------------------------ A4
def test_actuator_feasible_boxes_have_beta_inside_the_envelope(err):
    rng = np.random.default_rng(5)
    y1, y2 = ring_cells(16, rng=rng)
    ok = actuator_feasible(FIELD, y1, y2, err, LIMITS, splits=2)
    assert ok.sum() >= 8                                    # not vacuous
    ctrl = TrackingController(FIELD, k1=K1, k0=K0)
    J, T = LIMITS.max_jerk, LIMITS.max_turn_accel
    for i in np.flatnonzero(ok):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], 500), rng.uniform(y2.lo[i], y2.hi[i], 500)], 1)
        e, ed = sample_in_E(err, 500, rng)
        z = flat_state(FIELD, y, e, ed)
        a, _ = ctrl(z)
        for k in range(len(z)):
            c1, c2 = min(max(a[k, 0], -J), J), min(max(a[k, 1], -T), T)     # the action box, then the envelope
            out = envelope_row(z[k, 2], z[k, 3], z[k, 5], c1, c2, LIMITS.min_speed, LIMITS.max_speed,
                               LIMITS.max_accel, LIMITS.max_turn_rate, LIMITS.envelope_gain)
            assert out == (a[k, 0], a[k, 1])
        assert np.all((LIMITS.min_speed <= z[:, 2]) & (z[:, 2] <= LIMITS.max_speed))


def test_actuator_feasible_refuses_what_does_not_fit(err):
    y1, y2 = ring_cells(6, rng=np.random.default_rng(6))
    fast = Loiter(center=(0.0, 0.0), radius=8.0, speed=2.95)         # z3 + |e| may exceed max_speed = 3
    assert not actuator_feasible(fast, y1, y2, err, LIMITS).any()
    tight = ActionLimits(max_turn_rate=0.1)                            # z6 = v/R = 0.19 > 0.1
    assert not actuator_feasible(FIELD, y1, y2, err, tight).any()
    with pytest.raises(ValueError, match="max_speed"):
        actuator_feasible(FIELD, y1, y2, err, type("E", (), {"min_speed": 0.5})())


# ------------------------------------------------------------------------------------ the ZOH bound
def _held_period(ctrl, err, z0, a, b0, h, m, field=None):
    """One control period of the float closed loop from flat states z0 (n, 6) with the input a held, in m
    sub-samples of 4 RK4 substeps: (ξ(t) stayed in E(c⁺) (bool (n,)), max |M(z(t))·(b0 − β(z(t)))| (n,), and with
    ``field`` max |D′| along the period (:func:`dprime_float`), else None)."""
    cp = float(err.c_plus)
    n = len(z0)
    x, v1 = model.state_from_flat(z0, 1.0)
    s = np.concatenate([x, v1[:, None]], 1)
    inside = np.ones(n, bool)
    wmax = np.zeros(n)
    dmax = None if field is None else np.zeros(n)
    for _ in range(m):
        s, _ = model.advance(s, a, 1.0, h / (4 * m), 4, wrap=False)   # dt is per RK4 substep
        z = model.flat_from_state(s[:, :5], s[:, 5], 1.0)
        b, _ = ctrl(z)
        ee, eed = ctrl.errors(z)
        inside &= err.V(ee, eed) <= cp
        d = b0 - b
        wmax = np.maximum(wmax, np.sqrt(d[:, 0] ** 2 + (z[:, 2] * d[:, 1]) ** 2))
        if field is not None:
            dmax = np.maximum(dmax, np.linalg.norm(dprime_float(field, z, a), axis=1))
    return inside, wmax, dmax


def _zoh_measure(err, y1, y2, held, h, rng, n_per=10, m=40):
    """Float closed-loop periods started in each box with ξ0 ∈ E(0.8c): (max measured |w|, fraction of runs whose
    ξ(t) stayed in E(c⁺), as the bound assumes) per box. held 'beta': a = β(z0) (the tail); 'box': a random in
    the action box and w measured as |M(z(t))·(β(z0) − β(z(t)))|."""
    ctrl = TrackingController(FIELD, k1=K1, k0=K0)
    J, T = LIMITS.max_jerk, LIMITS.max_turn_accel
    sup, kept = np.zeros(len(y1)), np.zeros(len(y1))
    for i in range(len(y1)):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], n_per), rng.uniform(y2.lo[i], y2.hi[i], n_per)], 1)
        e, ed = sample_in_E(err, n_per, rng, level=0.8)
        z0 = flat_state(FIELD, y, e, ed)
        b0, _ = ctrl(z0)
        a = b0 if held == "beta" else np.stack([rng.uniform(-J, J, n_per), rng.uniform(-T, T, n_per)], 1)
        inside, wmax, _ = _held_period(ctrl, err, z0, a, b0, h, m)
        sup[i] = wmax[inside].max(initial=0.0)
        kept[i] = inside.mean()
    return sup, kept


@pytest.mark.parametrize("held, h", [("beta", 0.1), ("beta", 0.5)])
def test_zoh_bound_holds_the_measured_disturbance(err, held, h):
    rng = np.random.default_rng(7)
    y1, y2 = ring_cells(8, rng=rng)
    W = zoh_bound(FIELD, y1, y2, err, LIMITS, h, splits=2, held=held, y_splits=4)
    if h <= 0.1:
        assert np.all(np.isfinite(W))
    sup, kept = _zoh_measure(err, y1, y2, held, h, rng)
    assert kept.mean() > (0.5 if h <= 0.1 else 0.0)   # the hypothesis ξ(t) ∈ E(c⁺) holds (at h = 0.5 rarely)
    assert np.all(sup <= W), (sup, W)
    if h <= 0.1:
        assert np.all(sup > 0)                        # a real disturbance was measured
    if held == "beta" and h <= 0.1:                   # and the bound is not absurdly loose
        assert np.median(W / sup) < 50


def test_zoh_bound_grows_with_h_and_is_inf_where_undefined(err):
    y1, y2 = ring_cells(4, rng=np.random.default_rng(8))
    W1 = zoh_bound(FIELD, y1, y2, err, LIMITS, 0.1)
    W5 = zoh_bound(FIELD, y1, y2, err, LIMITS, 0.5)
    assert np.all(W5 > W1)
    c1, c2 = ia.Interval(np.array([-0.25]), np.array([0.25])), ia.Interval(np.array([-0.25]), np.array([0.25]))
    assert zoh_bound(FIELD, c1, c2, err, LIMITS, 0.1)[0] == np.inf
    for bad in (0.0, float("inf"), True):
        with pytest.raises(ValueError, match="'h'"):
            zoh_bound(FIELD, y1, y2, err, LIMITS, bad)


def test_E_margin_is_what_the_bounding_box_covers(err):
    # e_box is the e-radius of E(c⁺): c⁺·(P⁻¹)₁₁ ≤ e_box² (exact)
    el = err.ellipsoid
    cp = err.c * (1 + E_MARGIN)
    assert Fraction(err.e_box) ** 2 >= cp * el.Pinv11 and Fraction(err.ed_box) ** 2 >= cp * el.Pinv22


# ------------------------------------------------------------------------------------ the structured ZOH bound (S5')
from followset.error_set import ell_feedback_sup, zoh_terms  # noqa: E402
from followset.envelope import Envelope  # noqa: E402
from followset.fields import ConstantSpeed, VanDerPol  # noqa: E402

CS_LOITER = ConstantSpeed(Loiter(center=(0.0, 0.0), radius=8.0, speed=1.5), 2.0)     # harbor-like, v = 2 m/s
CS_PAPER = ConstantSpeed(VanDerPol(mu=1.0, scale=0.1, speed=0.05), 1.0)               # paper's field, v = 1 m/s


def dprime_float(field, z, a):
    """D' = y⁗ − TΨ[ẏ³] − 3HΨ[ẏ, ÿ] − JΨ·y⃛ in plain floats (world frame) for the held input a (N, 2)."""
    y = z[:, :2]
    z3, z4, z5, z6 = z[:, 2], z[:, 3], z[:, 4], z[:, 5]
    a1, a2 = a[:, 0], a[:, 1]
    w = np.stack([np.cos(z5), np.sin(z5)], 1)
    wp = np.stack([-w[:, 1], w[:, 0]], 1)
    yd = z3[:, None] * w
    ydd = z4[:, None] * w + (z3 * z6)[:, None] * wp
    R3, I3 = a1 - z3 * z6**2, 2 * z4 * z6 + z3 * a2
    y3 = R3[:, None] * w + I3[:, None] * wp
    dR, dI = -z4 * z6**2 - 2 * z3 * z6 * a2, 2 * a1 * z6 + 3 * z4 * a2
    y4 = (dR - z6 * I3)[:, None] * w + (dI + z6 * R3)[:, None] * wp               # (Ẏ3 + i z6 Y3)·e^{iθ}
    J, H = field.jacobian(y), field.hessian(y)
    T = field._eval_float("d3psi", y).reshape(-1, 2, 2, 2, 2)
    return (y4 - np.einsum("nijkl,nj,nk,nl->ni", T, yd, yd, yd) - 3 * np.einsum("nijk,nj,nk->ni", H, yd, ydd)
            - np.einsum("nij,nj->ni", J, y3))


def test_ell_feedback_sup_is_the_exact_support(err):
    S = ell_feedback_sup(err)
    rng = np.random.default_rng(11)
    u = rng.normal(size=(400_000, 4))
    u *= np.sqrt(float(err.c_plus) / err.V(u[:, :2], u[:, 2:]))[:, None]              # on ∂E(c⁺)
    ell_ = (K1 * K1 - K0) * u[:, 2:] + K1 * K0 * u[:, :2]
    n = np.linalg.norm(ell_, axis=1)
    assert n.max() <= S * (1 + 1e-12) and n.max() >= 0.98 * S                       # attained, never exceeded
    assert 0.3 < S < 0.45                                                              # brief: ≈ 0.38 at r = 0.1


@pytest.mark.parametrize("field", [CS_LOITER, CS_PAPER], ids=["loiter", "paper"])
def test_dw_dt_identity_against_finite_differences(err, field):
    """dw/dt = D' − ℓ(ξ) + k1·w along a held-input period (S5'), checked by central differences of w(t)."""
    rng = np.random.default_rng(12)
    n, m, h = 16, 400, 0.1
    y0 = field.limit_cycle(1.0)[rng.choice(50, n)] + rng.uniform(-0.25, 0.25, (n, 2))
    e, ed = sample_in_E(err, n, rng, 0.9)
    z0 = flat_state(field, y0, e, ed)
    ctrl = TrackingController(field, k1=K1, k0=K0)
    a, _ = ctrl(z0)
    x, v1 = model.state_from_flat(z0, 1.0)
    s = np.concatenate([x, v1[:, None]], 1)
    zs = [z0]
    for _ in range(m):
        s, _ = model.advance(s, a, 1.0, h / (2 * m), 2, wrap=False)   # dt is per RK4 substep
        zs.append(model.flat_from_state(s[:, :5], s[:, 5], 1.0))
    zs = np.array(zs)                                                                  # (m+1, n, 6)
    b = np.array([ctrl(zz)[0] for zz in zs])
    # w = y⃛ − y⃛* = M·(a − β) in the world frame
    d = a[None] - b
    w = (d[..., 0:1] * np.stack([np.cos(zs[..., 4]), np.sin(zs[..., 4])], -1)
         + (zs[..., 2] * d[..., 1])[..., None] * np.stack([-np.sin(zs[..., 4]), np.cos(zs[..., 4])], -1))
    dt = h / m
    fd = (w[2:] - w[:-2]) / (2 * dt)
    worst = 0.0
    for j in range(1, m, 37):
        ee, eed = ctrl.errors(zs[j])
        pred = dprime_float(field, zs[j], a) - ((K1 * K1 - K0) * eed + K1 * K0 * ee) + K1 * w[j]
        worst = max(worst, np.abs(fd[j - 1] - pred).max() / (1e-3 + np.abs(pred).max()))
    assert worst < 1e-3, worst
    # at t_k (w = 0) D' − ℓ is the whole slope, and it is not small: the identity is tested, not 0 = 0
    ee, eed = ctrl.errors(z0)
    slope0 = dprime_float(field, z0, a) - ((K1 * K1 - K0) * eed + K1 * K0 * ee)
    assert np.abs(w[1] / dt - slope0).max() < 1e-2 * np.abs(slope0).max()
    assert np.abs(slope0).max() > 0.05


def _cells_on(field, n, rng, width=0.5):
    p = field.limit_cycle(1.0)
    c = p[rng.choice(len(p), n)] + rng.uniform(-0.2, 0.2, (n, 2)) - width / 2
    return ia.Interval(c[:, 0], c[:, 0] + width), ia.Interval(c[:, 1], c[:, 1] + width)


@pytest.mark.parametrize("field", [CS_LOITER, CS_PAPER], ids=["loiter", "paper"])
def test_structured_zoh_bound_holds_simulations_and_encloses_D(err, field):
    rng = np.random.default_rng(13)
    env = Envelope()
    y1, y2 = _cells_on(field, 6, rng)
    h = 0.1
    out = zoh_terms(field, y1, y2, err, env, h, splits=2, y_splits=2)
    W, D = out["W"], out["D"]
    assert np.all(np.isfinite(W)) and np.all(W > 0)
    ctrl = TrackingController(field, k1=K1, k0=K0)
    n_per, m = 24, 40
    for i in range(len(y1)):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], n_per), rng.uniform(y2.lo[i], y2.hi[i], n_per)], 1)
        e, ed = sample_in_E(err, n_per, rng, level=0.95)
        z0 = flat_state(field, y, e, ed)
        a, _ = ctrl(z0)
        inside, wmax, dmax = _held_period(ctrl, err, z0, a, a, h, m, field=field)
        assert inside.mean() > 0.5                                  # the hypothesis ξ(t) ∈ E(c⁺) mostly holds
        assert np.all(wmax[inside] <= W[i]), (wmax.max(), W[i])
        assert np.all(dmax[inside] <= D[i]), (dmax.max(), D[i])      # the interval D̄ encloses the float D'
        assert wmax.max() > 0
    # the structured bound is tighter than the forward-mode one
    Wf = zoh_bound(field, y1, y2, err, env, h, splits=2, y_splits=2, method="forward")
    assert np.all(W < Wf)


def test_zoh_bound_method_and_w_try_are_checked(err):
    y1, y2 = _cells_on(CS_LOITER, 2, np.random.default_rng(14))
    with pytest.raises(ValueError, match="'method'"):
        zoh_bound(CS_LOITER, y1, y2, err, Envelope(), 0.1, method="taylor")
    with pytest.raises(ValueError, match="'w_try'"):
        zoh_terms(CS_LOITER, y1, y2, err, Envelope(), 0.1, w_try=-1.0)


# ------------------------------------------------------------------------------------ S5'': joint mean-value bound
from followset.error_set import _joint_bound  # noqa: E402


@pytest.mark.parametrize("field", [CS_LOITER, CS_PAPER], ids=["loiter", "paper"])
def test_joint_bound_encloses_float_D_minus_ell(err, field):
    """Ḡ ≥ sup |D' − ℓ(ξ)| at w = 0 (a = β(z): the second form at ω = 0), against the independent float D'
    (dprime_float) on dense samples of small y-boxes × E(c⁺); zoh_terms(joint=True) never loosens W."""
    rng = np.random.default_rng(21)
    p = field.limit_cycle(1.0)[rng.choice(200, 4)]
    hw = 0.005
    y1, y2 = ia.Interval(p[:, 0] - hw, p[:, 0] + hw), ia.Interval(p[:, 1] - hw, p[:, 1] + hw)
    G = _joint_bound(field, y1, y2, err, K1, K0, 3, err.W_max)
    assert np.all(np.isfinite(G))
    ctrl = TrackingController(field, k1=K1, k0=K0)
    n = 4000
    for i in range(len(p)):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], n), rng.uniform(y2.lo[i], y2.hi[i], n)], 1)
        e, ed = sample_in_E(err, n, rng, level=1.0)
        z = flat_state(field, y, e, ed)
        a, _ = ctrl(z)
        g = dprime_float(field, z, a) - ((K1 * K1 - K0) * ed + K1 * K0 * e)
        sup = np.linalg.norm(g, axis=1).max()
        assert sup <= G[i], (sup, G[i])
        assert sup > 0.2 * G[i]                  # not vacuous: within a factor 5 of the sampled sup
    out = zoh_terms(field, y1, y2, err, Envelope(), 0.1, splits=2, joint=True)
    assert np.all(np.isfinite(out["G"]))       # the bound is used (min with the separate one, never larger)
    assert np.all(out["W"] <= zoh_terms(field, y1, y2, err, Envelope(), 0.1, splits=2)["W"])
