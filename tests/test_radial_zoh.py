"""S6-R (followset.error_set.radial_zoh_bound): the ZOH bound of a rotation-equivariant field from a cell's radii.

The claim rests on two things, each tested against independent float computations here: the fields that declare
a rotation centre are equivariant about it (Ψ, JΨ, HΨ, ∂³Ψ at rotated points, and a field that is not equivariant
fails the same check), and the bound encloses the D' of simulated held periods (the flat chain integrated in floats
with the held β, from states sampled in E(c) on cells all around the circle), with S6's conclusion (ξ stays in the
region, ends in E(c)) wherever the bound is under D_max."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from followset import Loiter, TrackingController, VanDerPol, interval as ia, model
from followset.envelope import Envelope
from followset.error_set import (RADIAL_PIECE, cell_radii, design_ellipsoid, radial_zoh_bound, sampled_error_set,
                                 sampled_zoh_bound)
from followset.fields import ConstantSpeed, SympyField

sys.path.insert(0, str(Path(__file__).parent))
from test_error_set import _held_period, flat_state, sample_in_E  # noqa: E402

K1, K0, H = 2.0, 1.0, 0.1
#: harbor's and paper's 9 m family loiters at the backup speed 1 m/s, and a harbor-like 8 m one at 2 m/s
CS_9 = ConstantSpeed(Loiter(center=(12.0, 20.0), radius=9.0, speed=1.0), 1.0)
CS_9_CW = ConstantSpeed(Loiter(center=(-10.0, 6.0), radius=9.0, speed=1.0, clockwise=True), 1.0)
CS_8_FAST = ConstantSpeed(Loiter(center=(38.0, 42.0), radius=8.0, speed=1.5, gain=2.0), 2.0)


def _rot(phi):
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s], [s, c]])


def _equivariance_error(field, center, rng, n=40):
    """max relative error of Ψ, JΨ, HΨ, ∂³Ψ at c + R·p against the rotated values at c + p (random p, R)."""
    c = np.asarray(center, float)
    p = rng.uniform(-12, 12, (n, 2))
    worst = 0.0
    for i in range(n):
        R = _rot(rng.uniform(0, 2 * math.pi))
        y, yr = c + p[i], c + R @ p[i]
        pairs = [(field(yr[None])[0], R @ field(y[None])[0]),
                 (field.jacobian(yr[None])[0], R @ field.jacobian(y[None])[0] @ R.T),
                 (field.hessian(yr[None])[0], np.einsum("ia,abc,jb,kc->ijk", R, field.hessian(y[None])[0], R, R)),
                 (field.d3psi(yr[None])[0],
                  np.einsum("ia,abcd,jb,kc,ld->ijkl", R, field.d3psi(y[None])[0], R, R, R))]
        for got, want in pairs:
            worst = max(worst, float(np.max(np.abs(got - want)) / (1e-12 + np.max(np.abs(want)))))
    return worst


@pytest.mark.parametrize("field", [Loiter(center=(3.0, -2.0), radius=7.0, speed=1.5, gain=0.7),
                                   Loiter(center=(-1.0, 4.0), radius=5.0, clockwise=True), CS_9, CS_9_CW, CS_8_FAST],
                         ids=["loiter", "loiter-cw", "cs-9", "cs-9-cw", "cs-8-fast"])
def test_declared_rotation_centres_are_equivariance_centres(field):
    c = field.rotation_center()
    assert c is not None
    assert _equivariance_error(field, c, np.random.default_rng(3)) < 1e-9
    # the check bites: about another point the same field is not equivariant
    assert _equivariance_error(field, (c[0] + 1.0, c[1]), np.random.default_rng(3)) > 1e-3


@pytest.mark.parametrize("field", [VanDerPol(mu=1.0, scale=0.1, speed=0.05), SympyField("y2", "-y1"),
                                   ConstantSpeed(VanDerPol(mu=1.0, scale=0.1, speed=0.05), 1.0)],
                         ids=["vdp", "sympy", "cs-vdp"])
def test_other_fields_claim_no_rotation_centre(field):
    assert field.rotation_center() is None
    if isinstance(field, SympyField):      # a rotation field written as a formula is equivariant, but not claimed
        return
    assert _equivariance_error(field, (0.0, 0.0), np.random.default_rng(3)) > 1e-3


def test_cell_radii_enclose_the_distance_to_the_centre():
    rng = np.random.default_rng(0)
    c = (1.5, -2.0)
    lo = rng.uniform(-10, 10, (200, 2))
    w = rng.uniform(0.01, 3.0, (200, 2))
    y1, y2 = ia.Interval(lo[:, 0], lo[:, 0] + w[:, 0]), ia.Interval(lo[:, 1], lo[:, 1] + w[:, 1])
    r_lo, r_hi = cell_radii(c, y1, y2)
    for i in range(200):
        s = rng.uniform(0, 1, (400, 2)) * w[i] + lo[i]
        corners = np.array([[a, b] for a in (y1.lo[i], y1.hi[i]) for b in (y2.lo[i], y2.hi[i])])
        d = np.linalg.norm(np.concatenate([s, corners]) - c, axis=1)
        assert r_lo[i] <= d.min() and d.max() <= r_hi[i]
        assert d.max() - r_hi[i] > -1e-9                     # the upper end is a corner: tight
    lo0, hi0 = cell_radii(c, ia.Interval(np.array([1.0, 1.5]), np.array([2.0, 1.5])),
                          ia.Interval(np.array([-3.0, -2.0]), np.array([-1.0, -2.0])))
    assert np.all(lo0 == 0.0) and hi0[1] < 1e-100 and hi0[0] >= math.hypot(0.5, 1.0)    # boxes holding the centre


def _ring_cells(field, n, rng, width=0.5, spread=1.5):
    """n cells of side ``width`` around the field's circle, at random angles and radii within ±spread."""
    c = np.asarray(field.rotation_center())
    R = field.base.radius
    phi = rng.uniform(0, 2 * math.pi, n)
    rad = R + rng.uniform(-spread, spread, n)
    lo = c + np.stack([rad * np.cos(phi), rad * np.sin(phi)], 1) - width / 2
    return ia.Interval(lo[:, 0], lo[:, 0] + width), ia.Interval(lo[:, 1], lo[:, 1] + width)


@pytest.mark.parametrize("field,r", [(CS_9, 0.03), (CS_9_CW, 0.02), (CS_8_FAST, 0.03)],
                         ids=["cs-9", "cs-9-cw", "cs-8-fast"])
def test_radial_bound_holds_the_nonlinear_held_period(field, r):
    """Float held periods (flat chain, held β, 40 × 4 RK4 substeps) from y in the cell and ξ_k ∈ E(c): the D'
    along the period never exceeds the cell's radial D̄, and where D̄ ≤ D_max every run stays in the region and
    ends in E(c). The radial bound is also at most the box route's on the same cells (it is the tighter one)."""
    rng = np.random.default_rng(17)
    ell = design_ellipsoid(K1, K0)
    ses = sampled_error_set(ell, r, H)
    env = Envelope()
    y1, y2 = _ring_cells(field, 8, rng)
    D = radial_zoh_bound(field, *cell_radii(field.rotation_center(), y1, y2), ses, env, splits=2)
    assert np.all(np.isfinite(D))
    ctrl = TrackingController(field, k1=K1, k0=K0)
    closed = 0
    ratio = []
    for i in range(len(y1)):
        n = 24
        y = np.stack([rng.uniform(y1.lo[i], y1.hi[i], n), rng.uniform(y2.lo[i], y2.hi[i], n)], 1)
        e, ed = sample_in_E(ses, n, rng, level=1.0)
        z0 = flat_state(field, y, e, ed)
        a, _ = ctrl(z0)
        inside, _, dmax = _held_period(ctrl, ses.region, z0, a, a, H, 40, field=field)
        assert np.all(dmax[inside] <= D[i]), (dmax.max(), D[i])
        ratio.append(dmax.max() / D[i])
        if D[i] <= ses.D_max:
            closed += 1
            assert inside.all()
            x, v1 = model.state_from_flat(z0, 1.0)
            s = np.concatenate([x, v1[:, None]], 1)
            for _ in range(40):
                s, _ = model.advance(s, a, 1.0, H / 160, 4, wrap=False)
            ee, eed = ctrl.errors(model.flat_from_state(s[:, :5], s[:, 5], 1.0))
            assert np.all(ses.V(ee, eed) <= ses.c_float * (1 + 1e-6))
    assert min(ratio) > 0
    if field is CS_9:
        assert closed == len(y1)                          # S6-R's conclusion was exercised on every cell
        assert np.median(ratio) > 0.12                    # and within ~8× of the float sup of 24 runs (box route: ~25×)
    box = sampled_zoh_bound(field, y1, y2, ses, env, splits=2, y_splits=2)
    assert np.all(D <= box)


def test_radial_bound_depends_on_the_pieces_alone():
    """A cell's bound is the max over fixed pieces of radius: the same alone or among other cells, and the same
    for cells with the same radii anywhere around the circle (so certify and verify agree)."""
    ses = sampled_error_set(design_ellipsoid(K1, K0), 0.03, H)
    env = Envelope()
    rng = np.random.default_rng(2)
    r_lo = rng.uniform(7.0, 11.0, 30)
    r_hi = r_lo + rng.uniform(0.0, 0.8, 30)
    all_ = radial_zoh_bound(CS_9, r_lo, r_hi, ses, env)
    for i in (0, 7, 29):
        assert radial_zoh_bound(CS_9, r_lo[i:i + 1], r_hi[i:i + 1], ses, env)[0] == all_[i]
    # the pieces: a range inside one piece gets that piece's bound, a range over two the larger of the two
    k = int(9.0 / RADIAL_PIECE)
    one = radial_zoh_bound(CS_9, np.array([k * RADIAL_PIECE, (k + 1) * RADIAL_PIECE + 1e-3]),
                           np.array([(k + 0.5) * RADIAL_PIECE, (k + 1.5) * RADIAL_PIECE]), ses, env)
    both = radial_zoh_bound(CS_9, np.array([k * RADIAL_PIECE + 1e-3]), np.array([(k + 1.5) * RADIAL_PIECE]), ses, env)
    assert both[0] == max(one)


def test_radial_bound_is_inf_where_the_band_reaches_the_centre():
    ses = sampled_error_set(design_ellipsoid(K1, K0), 0.03, H)
    D = radial_zoh_bound(CS_9, np.array([0.0, 0.02, 9.0]), np.array([0.3, 0.05, 9.2]), ses, Envelope())
    assert np.isinf(D[0]) and np.isinf(D[1]) and np.isfinite(D[2])


def test_radial_bound_refuses_what_it_cannot_claim():
    ses = sampled_error_set(design_ellipsoid(K1, K0), 0.03, H)
    env = Envelope()
    one = np.array([9.0])
    with pytest.raises(ValueError, match="'field'.*not rotation-equivariant"):
        radial_zoh_bound(ConstantSpeed(VanDerPol(mu=1.0, scale=0.1, speed=0.05), 1.0), one, one, ses, env)
    with pytest.raises(ValueError, match="'piece'"):
        radial_zoh_bound(CS_9, one, one, ses, env, piece=0.1)
    with pytest.raises(ValueError, match="'refine'"):
        radial_zoh_bound(CS_9, one, one, ses, env, refine=-1)
    with pytest.raises(ValueError, match="r_lo <= r_hi"):
        radial_zoh_bound(CS_9, np.array([9.0]), np.array([8.0]), ses, env)
    with pytest.raises(ValueError, match="'ses'"):
        radial_zoh_bound(CS_9, one, one, ses.region, env)
