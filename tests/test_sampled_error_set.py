"""followset.error_set S6: the sampled-data error set (held input over each control period).

Checked against independent float computations: matrix norms by eigenvalues, the linear sampled loop with an
adversarial disturbance, and float simulations of the nonlinear flat chain with the held β (the D' of the
held motion, the error at the samples and between them)."""

import json
import math
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from followset import Loiter, TrackingController, model
from followset.fields import ConstantSpeed
from followset.envelope import Envelope
from followset.error_set import (EllipsoidError, SampledErrorSet, design_ellipsoid, error_set, sampled_error_set,
                                 sampled_matrix, sampled_zoh_bound, zoh_terms)

sys.path.insert(0, str(Path(__file__).parent))
from test_error_set import (CS_LOITER, CS_PAPER, _cells_on, _held_period, dprime_float, flat_state,  # noqa: E402
                            sample_in_E)

K1, K0 = 2.0, 1.0
H = 0.1
#: a wide loiter (the islands maps' field) at 1 m/s: small curvature and curvature variation, so S6 closes there
CS_LOITER_SLOW = ConstantSpeed(Loiter(center=(0.0, 0.0), radius=21.0, speed=2.0), 1.0)    # islands-like


@pytest.fixture(scope="module")
def ell():
    return design_ellipsoid(K1, K0)


@pytest.fixture(scope="module")
def ses(ell):
    return sampled_error_set(ell, 0.03, H)


def _P(ell):
    P11, P12, P22 = (float(x) for x in ell.P)
    return np.array([[P11, P12], [P12, P22]])


def _pnorm(P, M):
    """Induced P-norm of M (floats): sqrt of the largest eigenvalue of P⁻¹MᵀPM."""
    return math.sqrt(max(np.linalg.eigvals(np.linalg.solve(P, M.T @ P @ M)).real))


def _F(s):
    return np.array([[1 - K0 * s * s / 2, s - K1 * s * s / 2], [-K0 * s, 1 - K1 * s]])


def test_sampled_set_is_exact_and_consistent(ell, ses):
    P = _P(ell)
    F = np.array([[float(x) for x in row] for row in sampled_matrix(Fraction(H), ses.ellipsoid.k1,
                                                                     ses.ellipsoid.k0)])
    assert np.allclose(F, _F(H), rtol=0, atol=1e-15)
    rho = _pnorm(P, F)
    assert rho < float(ses.rho) < rho + 2e-6 < 1                       # ρ̄: an upper bound, 6 digits
    # between the samples the P-norm never grows (μ = 1), checked on a dense grid
    assert max(_pnorm(P, _F(s)) for s in np.linspace(0, H, 401)) <= 1 + 1e-12
    # the region's level and the ZOH budget (exact identities)
    assert ses.region.c == ses.c * (2 - ses.rho) ** 2
    assert ses.region.e_max == 0.03 and ses.e_sample < 0.03
    a, b = Fraction(H) ** 3 / 6, Fraction(H) ** 2 / 2
    assert ses.N2 == ell.P[0] * a * a + 2 * abs(ell.P[1]) * a * b + ell.P[2] * b * b
    assert Fraction(ses.D_max) ** 2 * ses.N2 <= (1 - ses.rho) ** 2 * ses.c
    assert Fraction(math.nextafter(ses.D_max, 1.0)) ** 2 * ses.N2 > (1 - ses.rho) ** 2 * ses.c
    assert Fraction(ses.c_float) <= ses.c                                # the end test never admits more
    # the budget scales with r, as the linear theory says
    assert sampled_error_set(ell, 0.06, H).D_max == pytest.approx(2 * ses.D_max, rel=1e-12)


def test_sampled_set_json_round_trip_and_tampering(ses):
    d = json.loads(json.dumps(ses.to_dict()))
    assert SampledErrorSet.from_dict(d) == ses
    for k, v in [("D_max", ses.D_max * 1.01), ("rho", "1/2"), ("c", "1/1000"), ("h", "1/5"), ("r", "1/4"),
                 ("c_float", ses.c_float * 1.01), ("e_max", 0.5)]:
        with pytest.raises(EllipsoidError):
            SampledErrorSet.from_dict(dict(d, **{k: v}))
    with pytest.raises(EllipsoidError, match="keys"):
        SampledErrorSet.from_dict(dict(d, extra=1))
    old = error_set(ses.ellipsoid, 0.03).to_dict()                       # the continuous-time format 1
    with pytest.raises(EllipsoidError, match="re-certify"):
        SampledErrorSet.from_dict(old)


def test_long_control_periods_are_refused_with_the_reason(ell):
    with pytest.raises(EllipsoidError, match="control period h = 1.0 s"):
        sampled_error_set(ell, 0.03, 1.0)
    with pytest.raises(ValueError, match="'h'"):
        sampled_error_set(ell, 0.03, -0.1)
    with pytest.raises(ValueError, match="'r'"):
        sampled_error_set(ell, 0.0, 0.1)
    # the budget shrinks with h (D_max ~ 1/h): h = 0.5 still contracts, with a far smaller budget per r
    assert sampled_error_set(ell, 0.03, 0.5).D_max < 0.3 * sampled_error_set(ell, 0.03, 0.1).D_max


def _linear_period(xi, D, s_grid, direction):
    """The exact sampled loop per axis with δ(s) = D·s·u (|δ̇| = D): ξ(s) = F(s)ξ_k + (∫(s−σ)δ, ∫δ), closed form."""
    out = []
    for s in s_grid:
        base = np.einsum("ij,njk->nik", _F(s), xi.reshape(-1, 2, 2))     # rows (e, ė), columns the 2 axes
        de, ded = D * s ** 3 / 6, D * s ** 2 / 2
        out.append(base + np.stack([de * direction, ded * direction], 1))
    return out


@pytest.mark.parametrize("factor, expect_inside", [(1.0, True), (6.0, False)])
def test_linear_sampled_loop_keeps_E_for_D_up_to_D_max(ell, ses, factor, expect_inside):
    rng = np.random.default_rng(3)
    n = 4000
    e, ed = sample_in_E(ses, n, rng, level=1.0)
    V0 = ses.V(e, ed)
    e, ed = e * np.sqrt(ses.c_float / V0)[:, None], ed * np.sqrt(ses.c_float / V0)[:, None]   # on ∂E(c)
    xi = np.stack([e, ed], 1)                                           # (n, 2 rows, 2 axes)
    # the worst direction for V at the end: along the gradient's ė-row (P12·e + P22·ė), and random ones
    g = ses.P12 * e + ses.P22 * ed
    u = np.where(rng.uniform(size=(n, 1)) < 0.5, g / np.linalg.norm(g, axis=1)[:, None],
                 rng.normal(size=(n, 2)))
    u /= np.linalg.norm(u, axis=1)[:, None]
    s_grid = np.linspace(0, H, 41)
    traj = _linear_period(xi, factor * ses.D_max, s_grid, u)
    Vs = np.array([ses.V(x[:, 0], x[:, 1]) for x in traj])             # (len(s), n)
    if expect_inside:
        assert np.all(Vs[-1] <= ses.c_float * (1 + 1e-9))              # back in E(c) at the next sample
        assert np.all(Vs <= float(ses.region.c) * (1 + 1e-9))           # in the region in between
    else:                                                               # a larger disturbance gets out: the test bites
        assert np.any(Vs[-1] > ses.c_float * (1 + 1e-6))


@pytest.mark.parametrize("field", [CS_LOITER_SLOW, CS_LOITER, CS_PAPER], ids=["loiter-1", "loiter-2", "paper"])
def test_sampled_zoh_bound_holds_the_nonlinear_held_period(ell, field):
    """Float simulations of the flat chain with the held β from ξ_k ∈ E(c): sup|D'| ≤ D̄ while ξ(t) is in the
    region, and where D̄ ≤ D_max every run stays in the region and ends in E(c) (S6's conclusion)."""
    rng = np.random.default_rng(21)
    ses = sampled_error_set(ell, 0.03, H)
    env = Envelope()
    y1, y2 = _cells_on(field, 6, rng)
    D = sampled_zoh_bound(field, y1, y2, ses, env, splits=2, y_splits=2)
    ref = zoh_terms(field, y1, y2, ses.region, env, H, splits=2, y_splits=2)["D_a"]
    assert np.all(np.isfinite(D)) and np.array_equal(D, ref)
    ctrl = TrackingController(field, k1=K1, k0=K0)
    n_per, m = 24, 40
    closed = 0
    for i in range(len(y1)):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], n_per), rng.uniform(y2.lo[i], y2.hi[i], n_per)], 1)
        e, ed = sample_in_E(ses, n_per, rng, level=1.0)
        z0 = flat_state(field, y, e, ed)
        a, _ = ctrl(z0)
        inside, _, dmax = _held_period(ctrl, ses.region, z0, a, a, H, m, field=field)
        assert np.all(dmax[inside] <= D[i]), (dmax.max(), D[i])       # the interval D̄ encloses the float D'
        assert dmax.max() > 0
        if D[i] <= ses.D_max:
            closed += 1
            assert inside.all()
            # the end state of the period: ξ(h) ∈ E(c)
            x, v1 = model.state_from_flat(z0, 1.0)
            s = np.concatenate([x, v1[:, None]], 1)
            for _ in range(m):                                          # as _held_period: m × 4 RK4 substeps
                s, _ = model.advance(s, a, 1.0, H / (4 * m), 4, wrap=False)
            z = model.flat_from_state(s[:, :5], s[:, 5], 1.0)
            ee, eed = ctrl.errors(z)
            assert np.all(ses.V(ee, eed) <= ses.c_float * (1 + 1e-6))
    if field is CS_LOITER_SLOW:
        assert closed == len(y1)                                             # the proof's conclusion was exercised


def test_refinement_only_tightens_and_still_encloses(ell):
    """``refine`` re-bounds failing cells on finer pieces: never looser, and still above the float D' sampled on
    the cell (paper's field at its sharpest bends, where the enclosure is loosest)."""
    ses = sampled_error_set(ell, 0.015, H)
    env = Envelope()
    field = ConstantSpeed(CS_PAPER.base, 0.6)
    rng = np.random.default_rng(5)
    y1, y2 = _cells_on(field, 8, rng)
    D0 = sampled_zoh_bound(field, y1, y2, ses, env, splits=2, y_splits=2)
    D1 = sampled_zoh_bound(field, y1, y2, ses, env, splits=2, y_splits=2, refine=(2, 2))
    assert np.all(D1 <= D0)
    assert np.any(D1 < D0) or np.all(D0 <= ses.D_max)       # something was refined unless all passed already
    ctrl = TrackingController(field, k1=K1, k0=K0)
    for i in range(len(y1)):
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], 200), rng.uniform(y2.lo[i], y2.hi[i], 200)], 1)
        e, ed = sample_in_E(ses.region, 200, rng)
        z = flat_state(field, y, e, ed)
        a, _ = ctrl(z)
        assert np.linalg.norm(dprime_float(field, z, a), axis=1).max() <= D1[i]
    for bad in ((1,), (9,), "2", (2.0,)):
        with pytest.raises(ValueError, match="refine"):
            sampled_zoh_bound(field, y1, y2, ses, env, refine=bad)
