"""Physics without the env: followset's eq. (2) and the env's pure integrator (trailer_env.dynamics)."""

import math

import numpy as np
import pytest

from followset import TrackingController, VanDerPol, model
from trailer_env import dynamics
from trailer_env.config import ActionLimits, SimConfig

SIM = SimConfig()
LIM = ActionLimits()


@pytest.mark.parametrize("hitch", [1.0, 2.0])
def test_constant_curvature_turn_trailer_on_inner_radius(hitch):
    """Tank on a circle of radius R: the trailer settles on sqrt(R² − ℓ²), hitch angle asin(ℓ/R)."""
    R, v = 5.0, 2.0
    u = np.array([v / R, 0.0])                       # constant turn rate, constant speed
    x = np.array([R, 0.0, math.pi / 2, math.pi / 2, v])   # tank on the circle, trailer straight behind
    f = lambda q: model.dynamics(q, u, hitch)  # noqa: E731
    for _ in range(1500):                            # 30 s
        x = model.rk4_step(f, x, 0.02)
    y = model.output(x, hitch)
    assert np.hypot(*x[:2]) == pytest.approx(R, abs=1e-9)           # tank stays on R
    assert np.hypot(*y) == pytest.approx(math.sqrt(R**2 - hitch**2), abs=1e-6)
    assert float(model.hitch_angle(x)) == pytest.approx(math.asin(hitch / R), abs=1e-6)


def test_steady_circle_through_env_integrator():
    """Flat input a = 0 with z6 = z3 / r: the trailer stays on radius r, the tank on sqrt(r² + ℓ²)."""
    r, v, hitch = 6.0, 2.0, 1.0
    z = np.array([[r, 0.0, v, 0.0, math.pi / 2, v / r]])   # trailer at (r, 0) heading north, turning left
    x, v1 = model.state_from_flat(z, hitch)
    s = np.concatenate([x, v1[:, None]], axis=1)
    for _ in range(300):                                     # 30 s
        s, sing = dynamics.advance(s, np.zeros((1, 2)), hitch, SIM)
        assert not sing.any()
    y = model.output(s[:, :5], hitch)[0]
    assert np.hypot(*y) == pytest.approx(r, abs=1e-5)
    assert np.hypot(*s[0, :2]) == pytest.approx(math.hypot(r, hitch), abs=1e-5)


def test_straight_line():
    s = dynamics.initial_state(np.array([[1.0, -2.0]]), np.array([0.3]), 1.5, 1.0)
    y0 = model.output(s[:, :5], 1.0)[0]
    for _ in range(100):                                      # 10 s
        s, _ = dynamics.advance(s, np.zeros((1, 2)), 1.0, SIM)
    y = model.output(s[:, :5], 1.0)[0]
    np.testing.assert_allclose(y, y0 + 15.0 * np.array([math.cos(0.3), math.sin(0.3)]), atol=1e-9)
    assert s[0, 4] == pytest.approx(1.5, abs=1e-12)
    assert float(model.hitch_angle(s[0, :5])) == pytest.approx(0.0, abs=1e-12)


def test_velocity_mode_error_dynamics():
    """Speed command from 1 to 2.5 m/s: e(t) = e0·(1 + t)·e^{−t} (ë + 2ė + e = 0, ė0 = 0)."""
    s = dynamics.initial_state(np.array([[0.0, 0.0]]), np.array([0.0]), 1.0, 1.0)
    vc = 2.5
    act = np.array([[2 * (vc - LIM.min_speed) / (LIM.max_speed - LIM.min_speed) - 1, 0.0]])
    speeds = []
    for _ in range(150):
        a = dynamics.flat_input(s, act, "velocity", LIM, 1.0)
        s, _ = dynamics.advance(s, a, 1.0, SIM)
        z = model.flat_from_state(s[:, :5], s[:, 5], 1.0)
        speeds.append(z[0, 2])
    t = 0.1 * np.arange(1, 151)
    expected = vc + (1.0 - vc) * (1 + t) * np.exp(-t)
    np.testing.assert_allclose(speeds, expected, atol=0.03)   # zero-order hold at 10 Hz
    assert speeds[-1] == pytest.approx(vc, abs=1e-3)
    assert abs(s[0, 3]) < 1e-9                                 # no steering: heading kept


def test_velocity_mode_turns_toward_command():
    s = dynamics.initial_state(np.array([[0.0, 0.0]]), np.array([0.0]), 2.0, 1.0)
    for _ in range(30):
        a = dynamics.flat_input(s, np.array([[0.0, 1.0]]), "velocity", LIM, 1.0)
        s, _ = dynamics.advance(s, a, 1.0, SIM)
    assert s[0, 3] > 0.5               # left command -> trailer heading increases
    assert np.all(np.isfinite(s))


@pytest.mark.parametrize("push, bound", [(1.0, LIM.max_speed), (-1.0, LIM.min_speed)])
def test_flat_envelope_keeps_speed_band(push, bound):
    s = dynamics.initial_state(np.array([[0.0, 0.0]]), np.array([0.0]), 1.5, 1.0)
    zs = []
    for _ in range(300):
        a = dynamics.flat_input(s, np.array([[push, 0.0]]), "flat", LIM, 1.0)
        s, sing = dynamics.advance(s, a, 1.0, SIM)
        assert not sing.any()
        zs.append(model.flat_from_state(s[:, :5], s[:, 5], 1.0)[0])
    zs = np.array(zs)
    assert zs[:, 2].max() <= LIM.max_speed + 0.1 and zs[:, 2].min() >= LIM.min_speed - 0.1   # soft envelope
    assert np.abs(zs[:, 3]).max() <= LIM.max_accel + 0.05
    assert zs[-1, 2] == pytest.approx(bound, abs=0.02)
    # without the envelope the same jerk would leave the band within seconds
    assert 1.5 + push * 0.5 * LIM.max_jerk * 3.0**2 > LIM.max_speed or push < 0


def test_singular_speed_is_handled():
    s = np.array([[0.0, 0.0, 0.2, 0.0, 0.0, 0.0]])     # x5 = 0: det A = 0
    for mode in ("velocity", "flat"):
        a = dynamics.flat_input(s, np.array([[0.5, 0.5]]), mode, LIM, 1.0)
        assert np.all(np.isfinite(a))
        s2, sing = dynamics.advance(s, a, 1.0, SIM)
        assert sing.all() and np.all(np.isfinite(s2))
        assert s2[0, 4] > 0                               # stall recovery drives forward
    with pytest.raises(model.SingularFeedbackError):
        model.flattened_feedback(s[0, :5], 0.0, np.zeros(2), on_singular="raise")


def test_batched_equals_rowwise():
    rng = np.random.default_rng(0)
    s = dynamics.initial_state(rng.uniform(-5, 5, (6, 2)), rng.uniform(-3, 3, 6), rng.uniform(0.5, 3, 6), 1.0)
    act = rng.uniform(-1, 1, (6, 2))
    for mode in ("velocity", "flat"):
        a = dynamics.flat_input(s, act, mode, LIM, 1.0)
        sb, _ = dynamics.advance(s, a, 1.0, SIM)
        for i in range(6):
            ai = dynamics.flat_input(s[i:i + 1], act[i:i + 1], mode, LIM, 1.0)
            si, _ = dynamics.advance(s[i:i + 1], ai, 1.0, SIM)
            np.testing.assert_allclose(sb[i], si[0], rtol=0, atol=1e-12)


def test_rollout_field_follows_the_field():
    """Started on the field with zero error, the env's integrator keeps ẏ ≈ Ψ(y) (paper map's VdP)."""
    field = VanDerPol(mu=1.0, scale=0.1, speed=0.05)
    s0 = TrackingController(field).state_on_field(np.array([20.0, 0.0]))
    traj = dynamics.rollout_field(s0, field, 1.0, SIM, 200)        # 20 s
    assert traj.shape == (201, 6)
    z = model.flat_from_state(traj[:, :5], traj[:, 5], 1.0)
    ydot = z[:, 2:3] * np.stack([np.cos(z[:, 4]), np.sin(z[:, 4])], axis=-1)
    err = np.linalg.norm(ydot - field(z[:, :2]), axis=-1)
    assert err.max() < 0.02 * np.linalg.norm(field(z[:, :2]), axis=-1).max()


def test_substeps_converge():
    s0 = dynamics.initial_state(np.array([[0.0, 0.0]]), np.array([0.0]), 1.0, 1.0)
    acts = np.random.default_rng(1).uniform(-1, 1, (100, 2))
    out = {}
    for n in (1, 16):
        sim, s = SimConfig(substeps=n), s0
        for a in acts:
            s, _ = dynamics.advance(s, dynamics.flat_input(s, a[None], "velocity", LIM, 1.0), 1.0, sim)
        out[n] = s
    assert np.abs(out[1] - out[16]).max() < 1e-3
