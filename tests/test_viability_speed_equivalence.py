"""The fast paths of the viable set are sound: exact nextafter, Taylor-mode AD enclosures."""

import numpy as np
import pytest
import sympy as sp

from followset import interval as ia
from followset.fields import Loiter, VanDerPol, Y1, Y2
from followset.interval.rounding import down, up
from followset.model import rk4_step
from followset.symbolic import compile_interval
from followset.validated import TaylorADCoefficients as _TaylorADCoefficients
from followset.validated import taylor_coefficients as _coefficients
from followset.viability import flow_enclosures


# ------------------------------------------------------------------ rounding
def test_fast_down_up_equal_nextafter_bit_for_bit():
    rng = np.random.default_rng(0)
    special = np.array([0.0, -0.0, 5e-324, -5e-324, np.inf, -np.inf, np.nan, 1.7976931348623157e308,
                        -1.7976931348623157e308, 1.0, -1.0, 2.2250738585072014e-308, -2.2250738585072014e-308])
    x = np.concatenate([rng.normal(size=3000) * 10.0 ** rng.integers(-300, 300, 3000), special,
                        rng.normal(size=100) * 1e-310])
    with np.errstate(over="ignore"):
        for f, d in ((down, -np.inf), (up, np.inf)):
            for arr in (x, x[:3000].reshape(30, 100), x[::3], x[:3000].reshape(30, 100).T,   # strided: copied
                        np.stack([x, -x], -1)[:, 1], x[:10], np.float64(1.5), 2.0):
                a, b = f(arr), np.nextafter(arr, d)
                assert np.shape(a) == np.shape(b) and np.asarray(a).dtype == np.asarray(b).dtype
                assert np.array_equal(np.asarray(a).view(np.int64), np.asarray(b).view(np.int64))


# ------------------------------------------------------------------ Taylor-mode AD coefficients
def _symbolic_coefficients(field, K):
    psi = sp.Matrix(field.expressions["psi"])
    y = sp.Matrix([Y1, Y2])
    lie = [y, psi]
    for _ in range(2, K + 2):
        lie.append(lie[-1].jacobian(y) * psi)
    co = [lie[k] / sp.factorial(k) for k in range(K + 2)]
    flat = [e for c in co[1:] for e in c]
    jac = [sp.diff(co[k][i], v) for k in range(1, K + 1) for i in range(2) for v in (Y1, Y2)]
    return compile_interval(flat, field.symbols), compile_interval(jac, field.symbols)


@pytest.mark.parametrize("field", [Loiter(center=(3.0, -2.0), radius=6.0, speed=1.5, gain=1.0),
                                   Loiter(radius=4.0, speed=0.7, gain=0.5, clockwise=True),
                                   VanDerPol(mu=1.0, scale=0.1)])
def test_ad_coefficients_enclose_lie_derivatives_at_points_of_the_box(field):
    K = 2
    cf = _TaylorADCoefficients(field, K)
    coef_sym, jac_sym = _symbolic_coefficients(field, K)
    rng = np.random.default_rng(1)
    c = np.array(field.center) + rng.uniform(-12, 12, size=(300, 2))
    lo, hi = c, c + rng.uniform(0.0, 0.6, size=(300, 2))
    box = (ia.Interval(lo[:, 0], hi[:, 0]), ia.Interval(lo[:, 1], hi[:, 1]))
    fc, J = cf.coefs_jac(*box)
    t1, t2 = cf.top(*box)
    ad = list(fc) + [t1, t2]
    for _ in range(5):
        p = rng.uniform(lo, hi)
        pt = (ia.Interval(p[:, 0]), ia.Interval(p[:, 1]))
        s_co = coef_sym(*pt, *field._param_values)
        s_jac = jac_sym(*pt, *field._param_values)
        for a, s in list(zip(ad, s_co)) + list(zip(J, s_jac)):
            # the real value lies in the (tight) point enclosure s; it must lie in a too
            assert np.all((a.lo <= s.hi) & (s.lo <= a.hi))
            m = s.mid
            tol = (s.hi - s.lo) + 1e-12 * np.abs(m)
            assert np.all((a.lo - tol <= m) & (m <= a.hi + tol))


def test_auto_uses_ad_for_polynomial_and_rational_fields():
    assert isinstance(_coefficients(Loiter(), 4), _TaylorADCoefficients)
    assert isinstance(_coefficients(VanDerPol(), 4), _TaylorADCoefficients)
    assert not isinstance(_coefficients(VanDerPol(), 4, "symbolic"), _TaylorADCoefficients)
    with pytest.raises(ValueError):
        _coefficients(Loiter(), 4, "nope")


@pytest.mark.parametrize("field", [Loiter(center=(38.0, 42.0), radius=8.0, speed=1.5, gain=1.0),
                                   Loiter(center=(0.0, 0.0), radius=21.0, speed=2.0, gain=1.0, clockwise=True)])
def test_loiter_tubes_and_images_enclose_rk4(field):
    """Enclosure property of the AD-based batched Lohner sets for the Loiter flow."""
    rng = np.random.default_rng(7)
    R = field.radius
    lo = np.array(field.center) + rng.uniform(-1.6 * R, 1.5 * R, size=(30, 2))
    cells = np.stack([lo, lo + 0.5], axis=2)
    horizon, dt, n_sub = field.period / 6, field.period / 120, 2
    fe = flow_enclosures(field, cells, horizon, dt, order=4, n_sub=n_sub)
    assert fe.ok.mean() > 0.9
    n_steps = int(np.ceil(horizon / dt - 1e-9))
    h = horizon / n_steps
    sub = 100                                           # RK4 steps per Taylor step
    fine = h / sub
    idx = np.nonzero(fe.ok)[0]
    starts = rng.uniform(cells[idx, :, 0][:, None], cells[idx, :, 1][:, None], size=(len(idx), 6, 2))
    (x0, x1), (y0, y1) = cells[idx, 0].T, cells[idx, 1].T
    corners = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                        np.stack([x0, y1], 1)], 1)
    y = np.concatenate([starts, corners], axis=1)       # (n, 10, 2)
    tlo, thi = fe.tube_lo[idx][:, :, None], fe.tube_hi[idx][:, :, None]
    for k in range(1, sub * n_steps + 1):
        y = rk4_step(field, y.reshape(-1, 2), fine).reshape(y.shape)
        t = k * fine
        col = min(int(t / (h / n_sub) - 1e-9), fe.tube_lo.shape[1] - 1)
        assert np.all((tlo[:, col] - 1e-7 <= y) & (y <= thi[:, col] + 1e-7)), t
        if k % sub == 0:                                # a step end: inside the Lohner rectangle
            j = k // sub
            Q, c, e = fe.rect_Q[idx, j], fe.rect_c[idx, j], fe.rect_e[idx, j]
            r = np.einsum("npi,nij->npj", y - c[:, None], Q)   # coordinates in the rectangle's frame
            assert np.all(np.abs(r) <= e[:, None] + 1e-7), j
    assert np.all((fe.img_lo[idx][:, None] - 1e-7 <= y) & (y <= fe.img_hi[idx][:, None] + 1e-7))
