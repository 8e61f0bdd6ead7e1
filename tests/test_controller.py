"""Tracking controller β(z) on top of the flattened feedback: y follows Ψ (paper, Fig. 7)."""


import numpy as np
import pytest
import shapely

from followset import Loiter, SympyField, TrackingController, VanDerPol, gamma, model
from followset.fields import VectorField


def tracking_errors(ctrl, res):
    """|e|, |ė| along a closed-loop result, shape (T, R)."""
    e, ed = ctrl.errors(model.flat_from_state(res.x, res.s[..., 5], ctrl.hitch))
    return np.linalg.norm(e, axis=-1), np.linalg.norm(ed, axis=-1)


def flow(field: VectorField, y0, t_end, dt):
    """RK4 solution of ẏ = Ψ(y) (independent of the controller), shape (T, ..., 2)."""
    y = np.array(y0, dtype=float)
    out = [y]
    for _ in range(int(round(t_end / dt))):
        y = model.rk4_step(field, y, dt)
        out.append(y)
    return np.array(out)


# ------------------------------------------------------------------ Fig. 7
def test_fig7_tracking_error_vanishes(fig7_run):
    ctrl, res = fig7_run
    ne, ned = tracking_errors(ctrl, res)
    assert np.all(ne[0] > 1.0), "starts must be off the field"
    late = res.t > 30.0
    assert ne[late].max() < 1e-4 and ned[late].max() < 1e-4, (ne[late].max(), ned[late].max())
    # the trailer speed z3 = |ẏ| never reaches the controller's singularity
    z3 = res.x[..., 4] * np.cos(res.x[..., 2] - res.x[..., 3])
    assert z3.min() > 0.1


def test_fig7_error_decays_at_designed_rate(fig7_run):
    """k1 = 2, k0 = 1: e(t) = (c1 + c2·t)·e^{−t}, so d log|e|/dt = −1 + O(1/t)."""
    ctrl, res = fig7_run
    ne, _ = tracking_errors(ctrl, res)
    win = (res.t >= 5.0) & (res.t <= 14.0)
    for r in range(ne.shape[1]):
        slope = np.polyfit(res.t[win], np.log(ne[win, r]), 1)[0]
        assert -1.2 <= slope <= -0.8, f"robot {r}: log|e| slope {slope:.3f}"
    # the same from the exact solution: |e(t)|·e^{t} is affine in t (within the window)
    t = res.t[win]
    for r in range(ne.shape[1]):
        g = ne[win, r] * np.exp(t)
        coef = np.polyfit(t, g, 1)
        assert np.abs(np.polyval(coef, t) - g).max() < 0.02 * np.abs(g).max()


def test_fig7_trailer_reaches_limit_cycle(fig7_run):
    ctrl, res = fig7_run
    field = ctrl.field
    period = field.period
    y = res.y                                           # (T, R, 2)
    last = res.t >= res.t[-1] - 1.1 * period
    # an independent RK4 solution of ẏ = Ψ(y) from the final y, over one period
    ref = flow(field, y[-1], period, 1e-3)              # (T', R, 2)
    for r in range(y.shape[1]):
        traj = shapely.linestrings(y[last, r])
        d = shapely.distance(traj, shapely.points(ref[:, 0]))   # robot r vs the cycle through robot 0
        assert d.max() < 1e-3, f"robot {r}: {d.max():.3g} m from the limit cycle"
        # the flow started from robot r's final point comes back (it is on a periodic orbit)
        assert np.linalg.norm(ref[-1, r] - y[-1, r]) < 0.1
    # the paper's cycle: Van der Pol with mu = 1 has amplitude ≈ 2.0 / scale in y1
    amp = np.abs(y[last, 0, 0]).max()
    assert 19.5 < amp < 20.5
    # started off the cycle: robot 2 starts near the equilibrium, far inside
    assert np.linalg.norm(y[0, 2]) < 5


HOPF = ("-y2 + y1*(1 - (y1**2 + y2**2)/25)", "y1 + y2*(1 - (y1**2 + y2**2)/25)")


def test_zero_order_hold_simulation_also_tracks():
    """simulate(): a held over each dt (what a digital controller does) still converges."""
    ctrl = TrackingController(SympyField(*HOPF))
    s0 = np.array([[2.0, 1.0, 0.3, 0.0, 1.0, 0.0], [9.0, -6.0, 1.0, 2.0, 2.0, 0.0]])
    res = ctrl.simulate(s0, 25.0, dt=0.02, substeps=2)
    assert res.a.shape == (len(res.t), 2, 2) and res.s.shape == (len(res.t), 2, 6)
    ne, _ = tracking_errors(ctrl, res)
    assert np.all(ne[0] > 1.0) and ne[res.t > 20].max() < 1e-4
    # a is really held: on each interval the state moved by RK4 under the stored a
    k = 100
    rhs = lambda q: model.closed_loop_dynamics(q, res.a[k], ctrl.hitch, on_singular="flag")
    q = model.rk4_step(rhs, model.rk4_step(rhs, res.s[k], 0.01), 0.01)
    np.testing.assert_allclose(q, res.s[k + 1], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ other fields
LOITER = Loiter(center=(5.0, -3.0), radius=8.0, speed=2.0)
def test_loiter_trailer_converges_to_circle():
    field = LOITER
    ctrl = TrackingController(field)
    c = np.array([5.0, -3.0])
    starts = np.array([
        [5.0 + 2.0 + 1.0, -3.0 + 1.0, 0.0, 0.0, 0.5, 0.0],        # inside, y at r ≈ 2.2
        [5.0 + 15.0, -3.0 - 4.0, 2.5, 2.0, 3.0, 0.0],              # outside, r ≈ 15
        [5.0 - 8.0, -3.0 + 0.5, 2.0, 3.0, 1.0, 0.3],               # near the circle, misaligned
    ])
    assert np.all(np.cos(starts[:, 2] - starts[:, 3]) > 0), "forward-branch starts"
    res = ctrl.simulate_continuous(starts, 40.0, dt=0.02)
    r = np.linalg.norm(res.y - c, axis=-1)
    assert np.abs(r[0] - 8.0).max() > 0.4
    late = res.t > 34.0
    assert np.abs(r[late] - 8.0).max() < 1e-2, np.abs(r[late] - 8.0).max()
    # on the circle the trailer moves counter-clockwise at the field's speed
    z3 = res.x[late, :, 4] * np.cos(res.x[late, :, 2] - res.x[late, :, 3])
    np.testing.assert_allclose(z3, 2.0, atol=5e-3)
    p = res.y[late] - c
    ang = np.unwrap(np.arctan2(p[..., 1], p[..., 0]), axis=0)
    assert np.all(np.diff(ang, axis=0) > 0)


def test_sympy_field_hopf_cycle():
    """A user field Ψ given as strings: the Hopf normal form with an attracting circle r = 5."""
    field = SympyField(*HOPF)
    ctrl = TrackingController(field)
    starts = np.array([[2.0, 1.0, 0.3, 0.0, 1.0, 0.0], [9.0, -6.0, 1.0, 2.0, 2.0, 0.0]])
    res = ctrl.simulate_continuous(starts, 25.0, dt=0.01)
    ne, ned = tracking_errors(ctrl, res)
    assert ne[0].min() > 0.5
    assert ne[res.t > 20].max() < 1e-4
    r = np.linalg.norm(res.y, axis=-1)
    assert np.abs(r[res.t > 20] - 5.0).max() < 1e-3


def test_sympy_field_matches_builtin_van_der_pol():
    """The same Ψ written as strings gives the same closed loop as VanDerPol(scale=0.1)."""
    sym = SympyField("y2", "-(y1**2/100 - 1)*y2 - y1")
    vdp = VanDerPol(mu=1.0, scale=0.1)
    s0 = np.array([[11.0, 5.0, 0.5, -0.3, 1.0, 0.0], [-3.0, 7.0, 2.0, 2.2, 2.0, 0.1]])
    a = TrackingController(sym).simulate_continuous(s0, 3.0, dt=0.01)
    b = TrackingController(vdp).simulate_continuous(s0, 3.0, dt=0.01)
    np.testing.assert_allclose(a.s, b.s, rtol=1e-9, atol=1e-9)
    assert np.abs(a.s[-1] - a.s[0]).max() > 1.0


# ------------------------------------------------------------------ gains
def test_faster_gains_converge_faster(fig7_run):
    ctrl, slow = fig7_run
    fast_ctrl = TrackingController(ctrl.field, k1=4.0, k0=4.0)     # double pole at −2
    fast = fast_ctrl.simulate_continuous(slow.s[0], 8.0, dt=slow.t[1] - slow.t[0])
    n = len(fast.t)
    ne_slow, _ = tracking_errors(ctrl, slow)
    ne_fast, _ = tracking_errors(fast_ctrl, fast)
    np.testing.assert_allclose(ne_fast[0], ne_slow[0])      # same starts
    w = (fast.t >= 5.0)
    assert np.all(ne_fast[w] < 0.05 * ne_slow[:n][w])
    slope = np.polyfit(fast.t[(fast.t >= 3) & (fast.t <= 7)],
                       np.log(ne_fast[(fast.t >= 3) & (fast.t <= 7), 0]), 1)[0]
    assert -2.4 <= slope <= -1.6


@pytest.mark.parametrize("k1,k0", [(0.0, 1.0), (2.0, 0.0), (-2.0, 1.0), (2.0, -1.0),
                                   (float("nan"), 1.0), (2.0, float("inf"))])
def test_invalid_gains(k1, k0):
    with pytest.raises(ValueError, match="gains"):
        TrackingController(VanDerPol(), k1=k1, k0=k0)


def test_controller_singular_at_zero_trailer_speed():
    ctrl = TrackingController(VanDerPol())
    z = np.array([[1.0, 1.0, 0.0, 0.5, 0.2, 0.3], [1.0, 1.0, 1.0, 0.5, 0.2, 0.3]])
    a, sing = ctrl(z)
    np.testing.assert_array_equal(sing, [True, False])
    assert np.all(np.isfinite(a)) and np.all(a[0] == 0)
    with pytest.raises(model.SingularFeedbackError):
        ctrl(z, on_singular="raise")


# ------------------------------------------------------------------ time scaling
@pytest.mark.parametrize("speed", [2.0, 3.0])
def test_field_speed_scales_time_only(speed):
    rng = np.random.default_rng(4)
    y = rng.uniform(-25, 25, (5000, 2))
    f1, fs = VanDerPol(scale=0.1), VanDerPol(scale=0.1, speed=speed)
    y = y[np.linalg.norm(f1(y), axis=1) > 1e-3]
    np.testing.assert_allclose(fs(y), speed * f1(y), rtol=1e-14)
    k1, ks = f1.curvature(y), fs.curvature(y)
    np.testing.assert_allclose(ks, k1, rtol=1e-12, atol=1e-15)
    assert np.ptp(k1) > 0.1
    g1, gs = gamma(f1, y), gamma(fs, y)
    np.testing.assert_allclose(gs[:, :2], g1[:, :2], rtol=0, atol=1e-12)
    assert np.abs(model.wrap_angle(gs[:, 2:4] - g1[:, 2:4])).max() < 1e-12
    np.testing.assert_allclose(gs[:, 4], speed * g1[:, 4], rtol=1e-12)
    assert fs.period == pytest.approx(f1.period / speed)
    assert fs.without_speed() == f1
