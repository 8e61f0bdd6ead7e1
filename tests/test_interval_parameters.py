"""Parameters enter the compiled interval code as degenerate intervals, so an operation between two parameters is
rounded outward like every other one (given as floats, mu·speed or scale² would be rounded to nearest, and an
output made of parameters only would be a float, not an enclosure)."""

import dataclasses
from fractions import Fraction

import numpy as np
from hypothesis import given, settings, strategies as st

from followset import interval as ia
from followset.fields import Y1, Y2, ConstantSpeed, VanDerPol, VectorField
from followset.validated import SymbolicCoefficients


@dataclasses.dataclass(frozen=True)
class _Drift(VectorField):
    """Ψ = (a·b, a·b·y2): its first component is a product of parameters only."""

    a: float = 0.1
    b: float = 0.3

    _param_names = ("a", "b")

    def _symbolic(self, p):
        return p["a"] * p["b"] + 0 * Y1, p["a"] * p["b"] * Y2


def _holds(iv, exact: Fraction) -> bool:
    return Fraction(float(iv.lo)) <= exact <= Fraction(float(iv.hi))


def test_a_product_of_parameters_is_enclosed_not_rounded_to_nearest():
    f = _Drift(a=0.1, b=0.3)
    exact = Fraction(0.1) * Fraction(0.3)
    assert Fraction(0.1 * 0.3) != exact                     # the float product is not the real one
    y = ia.Interval(np.array([0.5]))
    psi = f.interval("psi", y, y)
    assert _holds(psi[0][0], exact) and float(psi[0].lo[0]) < float(psi[0].hi[0])
    assert _holds(psi[1][0], exact * Fraction(0.5))
    # the Taylor coefficients of the batched symbolic route (validated): f^[1] = Ψ
    C, _ = SymbolicCoefficients(f, 2).series(np.array([[0.5, 0.5]]), np.array([[0.5, 0.5]]), jacobian=False)
    lo, hi = C[0, 1, 0]
    assert Fraction(float(lo)) <= exact <= Fraction(float(hi))


@settings(max_examples=60, deadline=None)
@given(mu=st.floats(0.1, 3.0), scale=st.floats(0.01, 1.0), speed=st.floats(0.05, 3.0),
       y1=st.floats(-5.0, 5.0), y2=st.floats(-5.0, 5.0))
def test_van_der_pol_hessian_encloses_the_exact_rational_value(mu, scale, speed, y1, y2):
    """HΨ[1, 0, 0] = −2·mu·scale²·speed·(y2 − cy): parameters multiplied with each other, then by y."""
    f = VanDerPol(mu=mu, scale=scale, center=(0.0, 0.0), speed=speed)
    H = f.interval("hessian", ia.Interval(np.array([y1])), ia.Interval(np.array([y2])))
    exact = -2 * Fraction(mu) * Fraction(scale) ** 2 * Fraction(speed) * Fraction(y2)
    assert _holds(H[4][0], exact)


def test_constant_speed_fields_take_their_parameters_as_intervals_too():
    f = ConstantSpeed(VanDerPol(mu=1.3, scale=0.1, speed=0.05), 0.7)
    ps = f.param_intervals
    assert len(ps) == len(f.param_values) and all(isinstance(p, ia.Interval) for p in ps)
    assert [float(p.lo) for p in ps] == list(f.param_values) == [float(p.hi) for p in ps]
    y1, y2 = ia.Interval(np.array([3.0]), np.array([3.2])), ia.Interval(np.array([1.0]), np.array([1.1]))
    out = f.interval_centered("psi", y1, y2)
    pts = np.stack(np.meshgrid(np.linspace(3.0, 3.2, 7), np.linspace(1.0, 1.1, 7)), -1).reshape(-1, 2)
    v = f(pts)
    for k in range(2):
        assert np.all(out[k].lo[0] <= v[:, k]) and np.all(v[:, k] <= out[k].hi[0])


def test_float_evaluation_still_takes_the_parameters_as_floats():
    """The float backend (the simulator's code) is unchanged: a·b is the float product, VdP its float formula."""
    y = np.array([[0.5, -0.25]])
    assert _Drift(a=0.1, b=0.3)(y)[0].tolist() == [0.1 * 0.3, 0.1 * 0.3 * -0.25]
    f = VanDerPol(mu=1.3, scale=0.1, center=(0.2, -0.1), speed=0.05)
    q1, q2 = 0.5 - 0.2, -0.25 + 0.1
    want = [0.05 * q2, 0.05 * (-1.3 * (0.1 ** 2 * q1 ** 2 - 1) * q2 - q1)]
    np.testing.assert_allclose(f(y)[0], want, rtol=1e-15, atol=0)
