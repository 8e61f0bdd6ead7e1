"""Kinematics (2), flat coordinates (5)-(6), the flattened feedback (Theorem 1), Φ and γ."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from followset import VanDerPol, gamma, model, phi
from followset.model import SingularFeedbackError

HITCHES = [1.0, 0.7, 2.5]


def ang_diff(a, b):
    """|a − b| modulo 2π, in [0, π]."""
    return np.abs(model.wrap_angle(np.asarray(a) - np.asarray(b)))


def random_states(rng, n, max_delta=np.radians(80), speed=(0.3, 3.0)):
    """x with x5 > 0 and |x3 − x4| < max_delta (forward branch)."""
    x4 = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(-max_delta, max_delta, n)
    return np.stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n),
                     x4 + d + 2 * np.pi * rng.integers(-2, 3, n), x4,
                     rng.uniform(*speed, n)], axis=-1)


# ------------------------------------------------------------------ eq. (2) vs eq. (6)
class SmoothInput:
    """a(t): a random sum of sinusoids per robot and per channel (smooth, bounded)."""

    def __init__(self, rng, n, amp=(0.1, 0.6), k=3):
        self.A = rng.uniform(-1, 1, (k, n, 2)) * np.array(amp) / k
        self.w = rng.uniform(0.3, 3.0, (k, n, 2))
        self.p = rng.uniform(0, 2 * np.pi, (k, n, 2))

    def __call__(self, t):
        # t: (n,) -> (n, 2)
        return np.sum(self.A * np.sin(self.w * t[None, :, None] + self.p), axis=0)


@pytest.mark.parametrize("hitch", HITCHES)
def test_closed_loop_follows_flat_system(hitch):
    """Eq. (2) under u = A⁻¹((v1, a2) − b) is the flat chain (6) in the coordinates z = φ(x, v1)."""
    rng = np.random.default_rng(int(hitch * 100))
    n, dt, t_end = 12, 1e-3, 3.0
    x0 = random_states(rng, n, max_delta=np.radians(45), speed=(2.0, 3.0))
    v10 = rng.uniform(-0.2, 0.2, n)
    a_of_t = SmoothInput(rng, n)

    # time is carried as an extra state so that a(t) is evaluated at RK4's stage times
    def f_state(q):
        return np.concatenate([model.closed_loop_dynamics(q[:, :6], a_of_t(q[:, 6]), hitch),
                               np.ones((n, 1))], axis=1)

    def f_flat(q):
        return np.concatenate([model.flat_dynamics(q[:, :6], a_of_t(q[:, 6])), np.ones((n, 1))], axis=1)

    s = np.concatenate([x0, v10[:, None], np.zeros((n, 1))], axis=1)
    q = np.concatenate([model.flat_from_state(x0, v10, hitch), np.zeros((n, 1))], axis=1)
    worst = 0.0
    moved = 0.0
    for _ in range(int(round(t_end / dt))):
        s = model.rk4_step(f_state, s, dt)
        q = model.rk4_step(f_flat, q, dt)
        z = model.flat_from_state(s[:, :5], s[:, 5], hitch)
        worst = max(worst, np.abs(z - q[:, :6]).max())
        moved = max(moved, np.abs(q[:, :6] - model.flat_from_state(x0, v10, hitch)).max())
    assert np.all(s[:, 4] > 0.5), "the run must stay far from the singular speed x5 = 0"
    assert moved > 1.0, "the test must actually move the robots"
    assert worst < 1e-8, f"z(x(t)) drifted from the flat system by {worst:.3g}"


@pytest.mark.parametrize("hitch", HITCHES)
def test_flat_dynamics_wrong_hitch_is_detected(hitch):
    """Sanity of the test above: z built with another ℓ does not follow (6)."""
    rng = np.random.default_rng(1)
    x = random_states(rng, 50)
    v1 = rng.uniform(-1, 1, 50)
    a = rng.uniform(-1, 1, (50, 2))
    s = np.concatenate([x, v1[:, None]], axis=1)
    sdot = model.closed_loop_dynamics(s, a, hitch)
    h = 1e-6
    zdot = (model.flat_from_state(x + h * sdot[:, :5], v1 + h * sdot[:, 5], hitch)
            - model.flat_from_state(x - h * sdot[:, :5], v1 - h * sdot[:, 5], hitch)) / (2 * h)
    np.testing.assert_allclose(zdot, model.flat_dynamics(model.flat_from_state(x, v1, hitch), a),
                               atol=1e-6, rtol=1e-6)
    other = hitch * 1.3
    zdot_other = (model.flat_from_state(x + h * sdot[:, :5], v1, other)
                  - model.flat_from_state(x - h * sdot[:, :5], v1, other)) / (2 * h)
    assert np.abs(zdot_other[:, 5] - a[:, 1]).max() > 1e-2


# ------------------------------------------------------------------ eq. (5) inverse
@pytest.mark.parametrize("hitch", HITCHES)
def test_state_from_flat_inverts_on_forward_branch(hitch):
    rng = np.random.default_rng(7)
    x = random_states(rng, 5000, max_delta=np.pi / 2 - 1e-3, speed=(1e-3, 20.0))
    v1 = rng.normal(size=5000)
    xb, v1b = model.state_from_flat(model.flat_from_state(x, v1, hitch), hitch)
    np.testing.assert_allclose(xb[:, [0, 1, 4]], x[:, [0, 1, 4]], rtol=1e-12, atol=1e-9)
    assert ang_diff(xb[:, 2], x[:, 2]).max() < 1e-9
    assert ang_diff(xb[:, 3], x[:, 3]).max() < 1e-12
    np.testing.assert_array_equal(v1b, v1)


def test_state_from_flat_picks_forward_branch():
    """(x5, δ) and (−x5, δ + π) give the same z; the inverse returns the x5 > 0 one."""
    rng = np.random.default_rng(8)
    x = random_states(rng, 200)
    rev = x.copy()
    rev[:, 4] = -x[:, 4]
    rev[:, 2] = x[:, 2] + np.pi
    np.testing.assert_allclose(model.flat_from_state(rev, 0.0), model.flat_from_state(x, 0.0),
                               atol=1e-12)
    xb, _ = model.state_from_flat(model.flat_from_state(rev, 0.0))
    assert np.all(xb[:, 4] > 0)
    assert ang_diff(xb[:, 2], x[:, 2]).max() < 1e-9


@settings(max_examples=200, deadline=None)
@given(z=st.lists(st.floats(-50, 50), min_size=6, max_size=6),
       hitch=st.sampled_from(HITCHES))
def test_flat_from_state_of_state_from_flat_is_identity(z, hitch):
    """Any z (with (z3, z6) ≠ 0) has a forward-branch preimage that maps back to it."""
    z = np.array(z)
    if np.hypot(z[2], hitch * z[5]) < 1e-6:
        return
    x, v1 = model.state_from_flat(z, hitch)
    assert x[4] >= 0
    np.testing.assert_allclose(model.flat_from_state(x, v1, hitch), z, rtol=1e-12, atol=1e-11)


# ------------------------------------------------------------------ Theorem 1
@pytest.mark.parametrize("hitch", HITCHES)
def test_decoupling_matrix_by_finite_differences(hitch):
    """(ż3, ż6) along ẋ = f + g·u equals A(x)·u + b(x); det A = −x5/ℓ."""
    rng = np.random.default_rng(11)
    n = 400
    x = random_states(rng, n, max_delta=np.radians(85), speed=(0.1, 5.0))
    u = rng.uniform(-3, 3, (n, 2))
    A, b = model.decoupling_matrix(x, hitch)
    assert A.shape == (n, 2, 2) and b.shape == (n, 2)
    xdot = model.dynamics(x, u, hitch)
    h = 1e-5
    zp = model.flat_from_state(x + h * xdot, 0.0, hitch)
    zm = model.flat_from_state(x - h * xdot, 0.0, hitch)
    fd = ((zp - zm) / (2 * h))[:, [2, 5]]
    pred = np.einsum("nij,nj->ni", A, u) + b
    np.testing.assert_allclose(pred, fd, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(np.linalg.det(A), -x[:, 4] / hitch, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("hitch", HITCHES)
def test_flattened_feedback_solves_decoupling(hitch):
    rng = np.random.default_rng(12)
    x = random_states(rng, 300, speed=(0.05, 8.0))
    v1 = rng.normal(size=300)
    a = rng.normal(size=(300, 2))
    u = model.flattened_feedback(x, v1, a, hitch)
    A, b = model.decoupling_matrix(x, hitch)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", A, u) + b, np.stack([v1, a[:, 1]], 1),
                               rtol=1e-9, atol=1e-9)
    # the closed loop: ẋ = f + g·u with this u, and v̇1 = a1
    s = np.concatenate([x, v1[:, None]], 1)
    sdot = model.closed_loop_dynamics(s, a, hitch)
    np.testing.assert_allclose(sdot[:, :5], model.dynamics(x, u, hitch), rtol=1e-14)
    np.testing.assert_array_equal(sdot[:, 5], a[:, 0])


# ------------------------------------------------------------------ singular feedback
def test_singular_feedback_raises():
    x = np.array([1.0, 2.0, 0.3, 0.1, 0.0])
    with pytest.raises(SingularFeedbackError, match="x5"):
        model.flattened_feedback(x, 0.5, [0.1, 0.2])
    with pytest.raises(SingularFeedbackError):
        model.closed_loop_dynamics(np.append(x, 0.5), [0.1, 0.2])
    with pytest.raises(SingularFeedbackError):  # below min_speed counts as singular
        model.flattened_feedback(np.array([0, 0, 0, 0, 1e-9]), 0.0, [0.0, 0.0])
    with pytest.raises(SingularFeedbackError):  # one singular row in a batch is enough
        model.flattened_feedback(np.array([[0, 0, 0, 0, 1.0], [0, 0, 0, 0, 0.0]]), 0.0,
                                 np.zeros((2, 2)))
    assert issubclass(SingularFeedbackError, ValueError)


def test_singular_feedback_flag_is_finite():
    rng = np.random.default_rng(3)
    x = random_states(rng, 20)
    x[::3, 4] = 0.0
    x[1, 4] = -0.0
    x[2, 4] = 1e-9
    v1 = rng.normal(size=20)
    a = rng.normal(size=(20, 2))
    u, sing = model.flattened_feedback(x, v1, a, on_singular="flag")
    assert np.all(np.isfinite(u))
    expect = np.abs(x[:, 4]) < model.DEFAULT_MIN_SPEED
    np.testing.assert_array_equal(sing, expect)
    assert sing.sum() >= 8
    np.testing.assert_array_equal(u[sing], 0.0)
    # regular rows are not affected by singular neighbours
    u_reg = model.flattened_feedback(x[~sing], v1[~sing], a[~sing])
    np.testing.assert_array_equal(u[~sing], u_reg)
    sdot = model.closed_loop_dynamics(np.concatenate([x, v1[:, None]], 1), a, on_singular="flag")
    assert np.all(np.isfinite(sdot))
    with pytest.raises(ValueError, match="on_singular"):
        model.flattened_feedback(x, v1, a, on_singular="ignore")


# ------------------------------------------------------------------ Φ (Prop. 3) and γ
@settings(max_examples=300, deadline=None)
@given(x1=st.floats(-50, 50), x2=st.floats(-50, 50), x4=st.floats(-10, 10),
       delta=st.floats(-np.radians(80), np.radians(80)), x5=st.floats(0.05, 30),
       v1=st.floats(-5, 5), hitch=st.sampled_from(HITCHES))
def test_phi_reproduces_state(x1, x2, x4, delta, x5, v1, hitch):
    x = np.array([x1, x2, x4 + delta, x4, x5])
    z = model.flat_from_state(x, v1, hitch)
    w = np.array([np.cos(z[4]), np.sin(z[4])])
    wp = np.array([-w[1], w[0]])
    y = model.output(x, hitch)
    ydot = z[2] * w                                 # (6) with a = 0
    yddot = z[3] * w + z[2] * z[5] * wp
    xb = phi(y, ydot, yddot, hitch)
    np.testing.assert_allclose(xb[[0, 1]], x[[0, 1]], atol=1e-9 * (1 + np.abs(x[[0, 1]]).max()))
    np.testing.assert_allclose(xb[4], x[4], rtol=1e-9)
    assert ang_diff(xb[2], x[2]) < 1e-9
    assert ang_diff(xb[3], x[3]) < 1e-9


def test_phi_batched_and_undefined():
    rng = np.random.default_rng(5)
    x = random_states(rng, (4, 7))
    z = model.flat_from_state(x, 0.3)
    w = np.stack([np.cos(z[..., 4]), np.sin(z[..., 4])], -1)
    wp = np.stack([-w[..., 1], w[..., 0]], -1)
    xb = phi(model.output(x), z[..., 2:3] * w, z[..., 3:4] * w + (z[..., 2] * z[..., 5])[..., None] * wp)
    assert xb.shape == (4, 7, 5)
    np.testing.assert_allclose(xb[..., 4], x[..., 4], rtol=1e-9)
    assert ang_diff(xb[..., 2], x[..., 2]).max() < 1e-9
    with pytest.raises(ValueError, match="ydot"):
        phi([0.0, 0.0], [0.0, 0.0], [1.0, 0.0])


def test_gamma_is_on_the_follow_manifold():
    """γ(y) gives ẏ = Ψ(y) and, with v1 of state_on_field, ÿ = L²_Ψ y (zero tracking error)."""
    from followset import TrackingController
    field = VanDerPol(scale=0.1)
    rng = np.random.default_rng(9)
    y = rng.uniform(-25, 25, (2000, 2))
    y = y[np.linalg.norm(field(y), axis=1) > 1e-2]
    ctrl = TrackingController(field)
    s = ctrl.state_on_field(y)
    np.testing.assert_allclose(model.output(s[:, :5]), y, atol=1e-12)
    e, ed = ctrl.errors(model.flat_from_state(s[:, :5], s[:, 5]))
    scale = 1 + np.linalg.norm(field(y), axis=1, keepdims=True) ** 2
    assert np.all(np.abs(e) < 1e-10 * scale)
    assert np.all(np.abs(ed) < 1e-9 * scale)
    assert np.all(s[:, 4] > 0)
    assert np.all(np.abs(model.hitch_angle(s[:, :5])) < np.pi / 2)


def test_gamma_along_converged_closed_loop(fig7_run):
    """After the tracking error has died out, the robot's state is γ(y(t)) (Section IV)."""
    ctrl, res = fig7_run
    assert np.all(np.isfinite(res.s))
    late = res.t > 40.0
    assert late.sum() > 1000
    x = res.x[late]                        # (T, R, 5)
    g = gamma(ctrl.field, res.y[late])
    np.testing.assert_allclose(g[..., [0, 1]], x[..., [0, 1]], atol=1e-6, rtol=0)
    np.testing.assert_allclose(g[..., 4], x[..., 4], atol=1e-6, rtol=0)
    assert ang_diff(g[..., 2], x[..., 2]).max() < 1e-6
    assert ang_diff(g[..., 3], x[..., 3]).max() < 1e-6
    # and at the start (off the field) it is not: the check has teeth
    x0, g0 = res.x[0], gamma(ctrl.field, res.y[0])
    assert np.abs(x0[:, 4] - g0[:, 4]).max() > 0.1


# ------------------------------------------------------------------ shapes
@pytest.mark.parametrize("call", [
    lambda: model.dynamics(np.zeros(4), np.zeros(2)),
    lambda: model.dynamics(np.zeros(5), np.zeros(3)),
    lambda: model.output(np.zeros((3, 6))),
    lambda: model.hitch_angle(np.zeros(2)),
    lambda: model.flat_from_state(np.zeros(6), 0.0),
    lambda: model.state_from_flat(np.zeros(5)),
    lambda: model.decoupling_matrix(np.zeros((2, 4))),
    lambda: model.flattened_feedback(np.ones(5), 0.0, np.zeros(3)),
    lambda: model.flattened_feedback(np.ones(4), 0.0, np.zeros(2)),
    lambda: model.flat_dynamics(np.zeros(5), np.zeros(2)),
    lambda: model.flat_dynamics(np.zeros(6), np.zeros(1)),
    lambda: model.closed_loop_dynamics(np.ones(5), np.zeros(2)),
    lambda: model.closed_loop_dynamics(np.ones(6), np.zeros(3)),
    lambda: phi(np.zeros(3), np.ones(3), np.ones(3)),
    lambda: phi(np.zeros(2), np.ones(2), np.ones(3)),
    lambda: phi(np.zeros((4, 2)), np.ones((3, 2)), np.ones((4, 2))),
    lambda: gamma(VanDerPol(), np.ones(3)),
], ids=lambda f: None)
def test_wrong_shapes_raise(call):
    with pytest.raises(ValueError, match="shape"):
        call()


# ------------------------------------------------------------------ compiled integrator
@pytest.mark.parametrize("hitch", HITCHES)
def test_advance_is_rk4_of_closed_loop_dynamics(hitch):
    """model.advance (one compiled call) = rk4_step substeps of closed_loop_dynamics, a held, then wrap."""
    rng = np.random.default_rng(21)
    x = random_states(rng, 40, speed=(0.2, 3.0))
    s = np.concatenate([x, rng.normal(size=(40, 1))], axis=1)
    a = rng.normal(size=(40, 2))
    out, sing = model.advance(s, a, hitch, 0.05, substeps=3)
    q = s
    for _ in range(3):
        q = model.rk4_step(lambda p: model.closed_loop_dynamics(p, a, hitch), q, 0.05)
    q[:, 2:4] = model.wrap_angle(q[:, 2:4])
    np.testing.assert_allclose(out, q, rtol=0, atol=1e-12)
    assert not sing.any()
    unwrapped, _ = model.advance(s, a, hitch, 0.05, substeps=3, wrap=False)
    assert ang_diff(unwrapped[:, 2:4], out[:, 2:4]).max() < 1e-12
    assert out.shape == s.shape and model.advance(s[0], a[0], hitch, 0.05)[0].shape == (6,)


def test_advance_singular_rows_stall_and_stay_finite():
    s = np.array([[0.0, 0.0, 0.3, 0.1, 0.0, 0.2], [0.0, 0.0, 0.3, 0.1, 1.0, 0.2]])
    a = np.array([[0.5, -0.5], [0.5, -0.5]])
    out, sing = model.advance(s, a, 1.0, 0.1, min_speed=1e-3, stall_accel=1.0)
    np.testing.assert_array_equal(sing, [True, False])
    assert np.all(np.isfinite(out)) and out[0, 4] > 0
    # the regular row is not affected by its singular neighbour
    np.testing.assert_array_equal(out[1], model.advance(s[1:], a[1:], 1.0, 0.1, min_speed=1e-3,
                                                        stall_accel=1.0)[0][0])
