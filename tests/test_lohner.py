"""The one QR-Lohner integrator (followset.validated.QRLohner) and the one Lie series, on their own.

The validated tubes (tests/test_validated.py) and the viable sets' flow enclosures
(tests/test_viability_enclosures.py) check the two callers; this checks the seams: a
batch is the same as its boxes one at a time, both a-priori rules and all coefficient
evaluators enclose fine RK4 solutions, and the Lie series is the field's derivatives.
"""

import dataclasses

import numpy as np
import pytest
import sympy as sp

from followset import interval as ia
from followset.fields import Loiter, VanDerPol
from followset.model import rk4_step
from followset.validated import (LohnerState, QRLohner, ScalarSymbolicCoefficients, SymbolicCoefficients,
                                 TaylorADCoefficients, auto_ad, taylor_coefficients)

VDP = VanDerPol(mu=1.0, scale=0.1)


def _boxes(rng, n, field, half=0.05):
    c = np.array(field.center) + rng.uniform(-8.0, 8.0, size=(n, 2))
    return np.stack([c - half, c + half], axis=2)


def test_lie_series_is_the_fields_derivatives():
    rng = np.random.default_rng(0)
    y = rng.uniform(-10, 10, size=(20, 2))
    for substitute in (False, True):
        ls = VDP.lie_series(3, substitute=substitute)
        assert ls.order == 3 and len(ls.coefficients) == 5 and len(ls.jacobians) == 3
        args = ls.symbols
        f = [sp.lambdify(args, list(c)) for c in ls.coefficients]
        pv = () if substitute else VDP._param_values
        for p in y:
            vals = [np.array(fk(*p, *pv), float) for fk in f]
            assert np.allclose(vals[0], p)
            assert np.allclose(vals[1], VDP(p), rtol=1e-12)
            assert np.allclose(vals[2], VDP.lie2(p) / 2, rtol=1e-12)            # f^[2] = L²y / 2!
            assert np.allclose(vals[3], VDP.lie3(p) / 6, rtol=1e-12, atol=1e-12)
        jac1 = sp.lambdify(args, list(ls.jacobians[0]))
        assert np.allclose(np.array(jac1(*y[0], *pv), float).reshape(2, 2), VDP.jacobian(y[0]))
    assert VDP.lie_series(3) is VDP.lie_series(3)                  # derived once
    with pytest.raises(ValueError, match="order"):
        VDP.lie_series(0)


def test_one_chooser_picks_the_evaluator():
    assert isinstance(taylor_coefficients(Loiter(), 4), TaylorADCoefficients)
    # "auto" is AD for polynomial (VanDerPol) and rational (Loiter) fields; the symbolic forms on request
    assert auto_ad(Loiter(), 4) is not None and auto_ad(VDP, 4) is not None
    assert isinstance(taylor_coefficients(VDP, 4), TaylorADCoefficients)
    assert isinstance(taylor_coefficients(VDP, 4, single_box=True), TaylorADCoefficients)
    assert isinstance(taylor_coefficients(VDP, 4, "symbolic"), SymbolicCoefficients)
    assert isinstance(taylor_coefficients(VDP, 4, "symbolic", single_box=True), ScalarSymbolicCoefficients)
    assert isinstance(taylor_coefficients(VDP, 4, "ad"), TaylorADCoefficients)
    with pytest.raises(ValueError, match="method"):
        taylor_coefficients(VDP, 4, "nope")
    with pytest.raises(ValueError, match="order"):
        taylor_coefficients(VDP, 0)
    with pytest.raises(ValueError, match="apriori_iterations"):
        QRLohner(taylor_coefficients(VDP, 4), apriori_iterations=0)


@pytest.mark.parametrize("order", [3, 5])
def test_evaluators_enclose_the_same_coefficients(order):
    """Batched symbolic, scalar symbolic and AD enclosures overlap and hold the float value at points."""
    rng = np.random.default_rng(1)
    b = _boxes(rng, 12, VDP, half=0.01)
    lo, hi = np.ascontiguousarray(b[:, :, 0]), np.ascontiguousarray(b[:, :, 1])
    out = [cf.series(lo, hi, jacobian=True, top=True) for cf in
           (SymbolicCoefficients(VDP, order), ScalarSymbolicCoefficients(VDP, order), TaylorADCoefficients(VDP, order))]
    for (C, J), (C2, J2) in zip(out, out[1:] + out[:1]):
        assert C.shape == C2.shape == (12, order + 2, 2, 2) and J.shape == J2.shape == (12, order + 1, 4, 2)
        assert np.all((C[..., 0] <= C2[..., 1]) & (C2[..., 0] <= C[..., 1]))
        assert np.all((J[:, 1:, :, 0] <= J2[:, 1:, :, 1]) & (J2[:, 1:, :, 0] <= J[:, 1:, :, 1]))
    C, _ = out[1]
    p = b.mean(axis=2)
    assert np.all((C[:, 1, :, 0] <= VDP(p)) & (VDP(p) <= C[:, 1, :, 1]))
    assert np.all((C[:, 2, :, 0] <= VDP.lie2(p) / 2) & (VDP.lie2(p) / 2 <= C[:, 2, :, 1]))
    # remainder / second are the series' own entries
    cf = SymbolicCoefficients(VDP, order)
    assert np.array_equal(cf.remainder(lo, hi), out[0][0][:, order + 1])
    assert np.array_equal(cf.second(lo, hi), out[0][0][:, 2])
    # first_order (Ψ and JΨ, the disturbance bound's inputs) is each evaluator's own k = 1 entry, bit for bit: the
    # AD class stops its jets at order 1
    for cf, (C, J) in zip((SymbolicCoefficients(VDP, order), ScalarSymbolicCoefficients(VDP, order),
                           TaylorADCoefficients(VDP, order)), out):
        C1, J1 = cf.first_order(lo, hi)
        assert np.array_equal(C1, C[:, 1]) and np.array_equal(J1, J[:, 1])


@pytest.mark.parametrize("field", [VDP, Loiter(center=(1.0, 2.0), radius=6.0, speed=1.5)])
def test_a_batch_is_its_boxes_one_at_a_time(field):
    rng = np.random.default_rng(2)
    boxes = _boxes(rng, 7, field)
    lohner = QRLohner(taylor_coefficients(field, 4))
    st = lohner.step(LohnerState.from_boxes(boxes), 0.05)
    assert st.verified.all() and st.finite.all()
    for i in range(len(boxes)):
        one = lohner.step(LohnerState.from_boxes(boxes[i:i + 1]), 0.05)
        for a, b in ((st.state.box, one.state.box), (st.state.r, one.state.r), (st.state.basis, one.state.basis),
                     (st.state.center, one.state.center), (st.apriori, one.apriori), (st.enclosure, one.enclosure)):
            assert np.array_equal(a[i:i + 1], b)


@pytest.mark.parametrize("tight", [False, True])
@pytest.mark.parametrize("method,single_box", [("auto", False), ("symbolic", False), ("symbolic", True)])
def test_steps_enclose_fine_rk4(tight, method, single_box):
    """The sets after each step, the a-priori enclosure and the sub-boxes hold RK4 solutions from the box."""
    rng = np.random.default_rng(3)
    boxes = _boxes(rng, 3 if single_box else 12, VDP, half=0.02)
    lohner = QRLohner(taylor_coefficients(VDP, 5, method, single_box=single_box), apriori_iterations=6, tight=tight)
    state = LohnerState.from_boxes(boxes)
    h, n_sub, fine = 0.1, 4, 200
    y = np.concatenate([rng.uniform(boxes[:, :, 0][:, None], boxes[:, :, 1][:, None], size=(len(boxes), 8, 2)),
                        boxes[:, :, 0][:, None], boxes[:, :, 1][:, None]], axis=1)
    for _ in range(6):
        st = lohner.step(state, h)
        assert st.verified.all() and st.finite.all()
        sub = st.sub_boxes(n_sub)
        assert np.all(sub[..., 0] >= st.enclosure[:, None, :, 0]) and np.all(st.enclosure[..., 0] >= st.apriori[..., 0])
        for k in range(1, fine + 1):
            y = rk4_step(VDP, y.reshape(-1, 2), h / fine).reshape(y.shape)
            s = min((k - 1) * n_sub // fine, n_sub - 1)
            for box in (st.apriori, st.enclosure, sub[:, s]):
                assert np.all((box[:, None, :, 0] - 1e-9 <= y) & (y <= box[:, None, :, 1] + 1e-9))
        b = st.state.box
        assert np.all((b[:, None, :, 0] - 1e-9 <= y) & (y <= b[:, None, :, 1] + 1e-9))
        # and in the Lohner set ŷ + A·[r]
        local = np.einsum("npi,nij->npj", y - st.state.center[:, None], st.state.basis)
        r = st.state.r
        assert np.all((r[:, None, :, 0] - 1e-9 <= local) & (local <= r[:, None, :, 1] + 1e-9))
        state = st.state


def test_too_long_a_step_is_not_verified():
    boxes = _boxes(np.random.default_rng(4), 3, VDP)
    lohner = QRLohner(taylor_coefficients(VDP, 4))
    st = lohner.step(LohnerState.from_boxes(boxes), 50.0)
    assert not st.verified.any()


def test_start_state_is_the_box():
    boxes = _boxes(np.random.default_rng(5), 4, VDP)
    s = LohnerState.from_boxes(boxes)
    assert np.array_equal(s.box, boxes) and np.array_equal(s.basis, np.broadcast_to(np.eye(2), (4, 2, 2)))
    r = ia.Interval(s.r[:, 0, 0], s.r[:, 0, 1])
    assert np.all((r.lo <= boxes[:, 0, 0] - s.center[:, 0]) & (boxes[:, 0, 1] - s.center[:, 0] <= r.hi))


def test_disturbed_step_radius_guess_is_only_a_starting_point():
    """QRLohner.disturb's ``rho`` (the previous step's 1.5·δ, QRLohner.next_rho) only changes where the search for
    a proved radius starts: no guess (NaN) gives the bits of no ``rho``; a guess far too small is retried to a
    proved bound; every proved δ is below its radius, and the disturbed sets hold float solutions of the
    inclusion (pushes of |u| = η·|Ψ| perpendicular to Ψ, both signs) over a step."""
    field = Loiter(center=(0.0, 0.0), radius=6.0, speed=1.0)
    rng = np.random.default_rng(9)
    lo = rng.uniform(-9, 9, size=(40, 2))
    boxes = np.stack([lo, lo + 0.3], axis=2)
    lohner = QRLohner(taylor_coefficients(field, 4))
    lohner.first = taylor_coefficients(field, 1)
    eta, h = 0.03, 0.5
    state = LohnerState.from_boxes(boxes)
    plain = lohner.step(state, h, relative=eta)
    nan = lohner.step(state, h, relative=eta, rho=np.full(len(boxes), np.nan))
    assert np.array_equal(plain.deviation, nan.deviation) and np.array_equal(plain.state.box, nan.state.box)
    tiny = lohner.step(state, h, relative=eta, rho=np.full(len(boxes), 1e-15))
    assert plain.verified.all() and tiny.verified.all()
    assert np.all(tiny.deviation > 1e-15) and np.allclose(tiny.deviation, plain.deviation, rtol=0.05)
    with pytest.raises(ValueError, match="'rho'"):
        lohner.step(state, h, relative=eta, rho=np.ones(3))
    with pytest.raises(ValueError, match="'st'"):
        lohner.next_rho(lohner.step(state, h))
    nxt = lohner.next_rho(plain)
    assert np.all(nxt > plain.deviation) and np.isnan(QRLohner.next_rho(
        dataclasses.replace(plain, verified=np.zeros(len(boxes), bool)))).all()
    # the next step from the guess: its sets hold pushed float solutions
    st2 = lohner.step(plain.state, h, relative=eta, rho=nxt)
    assert st2.verified.all()
    for sign in (1.0, -1.0):
        y = boxes.mean(axis=2).copy()
        n = 400
        for _ in range(2 * n):
            def f(p):
                v = field(p)
                return v + sign * eta * np.stack([-v[:, 1], v[:, 0]], 1)
            k1 = f(y)
            k2 = f(y + 0.5 * h / n * k1)
            k3 = f(y + 0.5 * h / n * k2)
            k4 = f(y + h / n * k3)
            y = y + h / n / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        b = st2.state.box
        assert np.all((b[:, :, 0] - 1e-9 <= y) & (y <= b[:, :, 1] + 1e-9))
