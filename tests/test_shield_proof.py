"""The shield's proof obligations (issue #12, design docs/design/shield_proof.md §1, §4, §5), each against an
independent float check:

* the continuous-time motion bound (trailer_env.motion) against finely integrated point paths of the env model;
* the RK4 defect constant RK_EPS (assumption A2) against 64-substep re-integration;
* one envelope for everybody: every applied flat input lies in the agent's set A(z) (random, adversarial and
  an always-overridden agent), and the trailer speed / turn rate stay in the envelope;
* continuous time: every shielded step re-integrated with 64 substeps has no overlap, no workspace exit and
  no hitch angle beyond the bound, at control_period 0.1 s and (unverified) 0.5 s;
* the end test (A9) and the per-substep margins as the kernels compute them;
* the config refusals (removed tolerances, another control period or envelope, min_speed, unverified).

The tests read the proof terms from ``shield.proof`` (:func:`trailer_env.shield.proof_terms`), never
hard-coded numbers.
"""

import logging
import math

import numpy as np
import pytest

from followset import model
from followset.certificate import cached_certificate
from followset.mapspec import load_map
from trailer_env import kernels, shield_kernels as sk
from trailer_env.config import ActionLimits, ShieldConfig
from trailer_env.env import TankTrailerEnv
from trailer_env.geometry import MapGeometry
from trailer_env.motion import substep_motion_row
from trailer_env.policies import AdversarialPolicy, RandomPolicy
from trailer_env.shield import FollowSetShield, proof_terms

log = logging.getLogger(__name__)

HITCH, TANK, TRAILER = 1.0, (1.0, 0.6), (0.6, 0.4)       # [m] the built-in robot
R_TANK = math.hypot(TANK[0] / 2, TANK[1] / 2)
R_TRAILER = max(math.hypot(TRAILER[0] / 2, TRAILER[1] / 2), HITCH)
#: [m/s] the envelope's documented soft overshoot of the speed band (trailer_env.dynamics.flat_input)
SPEED_TOLERANCE = 0.1
#: [rad/s] the turn-rate band is reached exactly by the envelope when envelope_gain·control_period = 1
#: (0.5 s at the defaults); the env's RK4 reproduces z6(t) = z6 + a2·t only to its defect (measured
#: 1.7e-6 rad/s over a 0.5 s period of 5 substeps, unshielded), hence this slack
TURN_TOLERANCE = 1e-5


#: the config of the tests on the maps' own certificates: paper's and harbor's own backups do not prove their tail,
#: so the default shield (proved_only=True) refuses them; these tests check parts of the theorem that hold for
#: every backup (applied inputs in the agent's set, continuous time, the config checks), on the explicit opt-in
UNPROVED = {"proved_only": False}


@pytest.fixture(scope="module")
def certs():
    return {name: cached_certificate(load_map(name)) for name in ("paper", "harbor", "islands:3")}


# ----------------------------------------------------------------- independent float references
def _points(s):
    """(N, K, 2) robot points of states s (N, ≥4): tank corners and edge midpoints (within R_TANK of the tank
    centre), trailer corners and edge midpoints, and 5 points of the hitch bar (within R_TRAILER of y)."""
    x0, x1, x3, x4 = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
    y = np.stack([x0 - HITCH * np.cos(x4), x1 - HITCH * np.sin(x4)], -1)
    out = []
    for c, h, (L, W) in ((np.stack([x0, x1], -1), x3, TANK), (y, x4, TRAILER)):
        for u, v in ((1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (0, 1), (-1, 0), (0, -1)):
            dx, dy = u * L / 2, v * W / 2
            out.append(c + np.stack([np.cos(h) * dx - np.sin(h) * dy, np.sin(h) * dx + np.cos(h) * dy], -1))
    for t in np.linspace(0, 1, 5):
        out.append(y + t * HITCH * np.stack([np.cos(x4), np.sin(x4)], -1))
    return np.stack(out, 1)


def _agent_set_contains(z, a, lim: ActionLimits, tol=1e-9):
    """Independent test of a ∈ A(z) = {envelope(z, c·(J, T)) : c ∈ [−1, 1]²}: the envelope clips each
    component to an interval [lo, hi] (dynamics.flat_input's rule), so A(z) is the box
    [clip(−J, lo1, hi1), clip(J, lo1, hi1)] × [clip(−T, lo2, hi2), clip(T, lo2, hi2)]."""
    g, k = lim.envelope_gain, 0.5 * lim.envelope_gain
    z3, z4, z6 = z[2], z[3], z[5]
    acc_hi = min(lim.max_accel, k * (lim.max_speed - z3))
    acc_lo = max(-lim.max_accel, k * (lim.min_speed - z3))
    acc_hi = max(acc_hi, acc_lo)
    lo1, hi1 = g * (acc_lo - z4), g * (acc_hi - z4)
    lo2, hi2 = g * (-lim.max_turn_rate - z6), g * (lim.max_turn_rate - z6)
    b1 = (min(max(-lim.max_jerk, lo1), hi1), min(max(lim.max_jerk, lo1), hi1))
    b2 = (min(max(-lim.max_turn_accel, lo2), hi2), min(max(lim.max_turn_accel, lo2), hi2))
    return b1[0] - tol <= a[0] <= b1[1] + tol and b2[0] - tol <= a[1] <= b2[1] + tol


# ----------------------------------------------------------------- motion bound (design §4, A8)
def _random_flat(rng, n, z3_lo=0.05, z3_hi=3.5):
    z = np.zeros((n, 6))
    z[:, 0:2] = rng.uniform(-5, 5, (n, 2))
    z[:, 2] = rng.uniform(z3_lo, z3_hi, n)
    z[:, 3] = rng.uniform(-2.0, 2.0, n)
    z[:, 4] = rng.uniform(-np.pi, np.pi, n)
    z[:, 5] = rng.uniform(-1.5, 1.5, n)
    a = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-3, 3, n)])
    return z, a


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.5])
def test_motion_bounds_hold_on_sampled_paths(dt):
    """Sampled paths of every robot point (64 RK4 substeps of the env model, a held) never exceed the
    bounds of substep_motion_row, nor does the hitch-angle change; where z3 stays positive the bounds are
    finite. The sampled length is a lower bound of the true length, the RK4 reference is accurate to
    < 1e-9 m here (see test_rk_eps_bounds_the_rk4_defect), far below the 1e-6 slack."""
    rng = np.random.default_rng(int(dt * 1000))
    n, fine = 400, 64
    z, a = _random_flat(rng, n)
    x, v1 = model.state_from_flat(z, HITCH)
    s = np.concatenate([x, v1[:, None]], 1)
    pts = [_points(s)]
    delta = [x[:, 2] - x[:, 3]]
    q = s
    for _ in range(fine):
        q, sing = model.advance(q, a, HITCH, dt / fine, 1, wrap=False)
        pts.append(_points(q))
        delta.append(q[:, 2] - q[:, 3])
    pts = np.stack(pts)                                           # (fine + 1, n, K, 2)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1).sum(0)    # (n, K) sampled path lengths
    ddelta = np.abs(np.stack(delta) - delta[0]).max(0)
    finite = 0
    worst = 0.0
    for i in range(n):
        s_tr, s_tk, d_h = substep_motion_row(z[i, 2], z[i, 3], z[i, 5], a[i, 0], a[i, 1], dt, HITCH, R_TRAILER,
                                             R_TANK)
        assert s_tr >= seg[i, 8:].max() - 1e-6, (i, s_tr, seg[i, 8:].max())
        assert s_tk >= seg[i, :8].max() - 1e-6, (i, s_tk, seg[i, :8].max())
        assert d_h >= ddelta[i] - 1e-6, (i, d_h, ddelta[i])
        if math.isfinite(s_tk):
            finite += 1
            worst = max(worst, seg[i, :8].max() / s_tk)
        # z3 stays ≥ its exact minimum > 0 on the substep: the bound must be finite there
        t = np.linspace(0, dt, 201)
        if np.min(z[i, 2] + z[i, 3] * t + 0.5 * a[i, 0] * t * t) > 1e-3:
            assert math.isfinite(s_tk) and math.isfinite(d_h)
    assert finite > n // 2
    log.info("dt %s: %d finite bounds, largest sampled / bound ratio (tank) %.3f", dt, finite, worst)


def test_motion_bound_domain_and_exactness():
    """Out of the domain: (inf, inf, inf); z3 reaching 0 with z6 = 0: s_tank = d_hitch = inf; a straight run
    at constant speed: the trailer bound is the exact path length (up to the 1e-12 inflation)."""
    assert substep_motion_row(np.nan, 0, 0, 0, 0, 0.1, 1.0, 1.0, 0.5) == (math.inf,) * 3
    assert substep_motion_row(1.0, 0, 0, 0, 0, 0.0, 1.0, 1.0, 0.5) == (math.inf,) * 3
    assert substep_motion_row(1.0, 0, 0, 0, 0, 0.1, -1.0, 1.0, 0.5) == (math.inf,) * 3
    assert substep_motion_row(1.0, 0, 0, 0, 0, 0.1, 1.0, -1.0, 0.5) == (math.inf,) * 3
    s_tr, s_tk, d_h = substep_motion_row(0.1, -2.0, 0.0, 0.0, 0.0, 0.1, 1.0, 1.0, 0.5)    # z3 crosses 0
    assert math.isfinite(s_tr) and s_tk == math.inf and d_h == math.inf
    s_tr, s_tk, d_h = substep_motion_row(2.0, 0.0, 0.0, 0.0, 0.0, 0.1, 1.0, 1.0, 0.5)
    assert 0.2 <= s_tr <= 0.2 * (1 + 1e-11) and d_h == 0.0 and 0.2 <= s_tk <= 0.2 * (1 + 1e-11)


def test_rk_eps_bounds_the_rk4_defect():
    """A2: one RK4 substep of length RK_DT_MAX against 64 substeps of RK_DT_MAX/64 (the continuous solution
    to < 1e-11 m, checked against 256), from 20 000 random states in the envelope with inputs in the agent's
    set: robot points (centres + radius × heading error) and hitch angle. The constants hold with a
    safety factor ≥ 10 over the measured worst case."""
    lim = ActionLimits()
    rng = np.random.default_rng(0)
    n = 20000
    dt = sk.RK_DT_MAX
    z = np.zeros((n, 6))
    z[:, 2] = rng.uniform(lim.min_speed, lim.max_speed + SPEED_TOLERANCE, n)
    z[:, 3] = rng.uniform(-lim.max_accel, lim.max_accel, n)
    z[:, 4] = rng.uniform(-np.pi, np.pi, n)
    z[:, 5] = rng.uniform(-lim.max_turn_rate, lim.max_turn_rate, n)
    c = rng.uniform(-1, 1, (n, 2))
    m = rng.random(n) < 0.3
    c[m] = np.sign(c[m])                                           # corners of the action box too
    a = np.empty((n, 2))
    kernels.envelope_kernel(z, np.ascontiguousarray(c * [lim.max_jerk, lim.max_turn_accel]), lim.min_speed,
                            lim.max_speed, lim.max_accel, lim.max_turn_rate, lim.envelope_gain, a)
    x, v1 = model.state_from_flat(z, HITCH)
    s = np.concatenate([x, v1[:, None]], 1)
    s1, _ = model.advance(s, a, HITCH, dt, 1, wrap=False)
    s64, _ = model.advance(s, a, HITCH, dt / 64, 64, wrap=False)
    s256, _ = model.advance(s, a, HITCH, dt / 256, 256, wrap=False)

    def point_err(p, q):
        yp = p[:, :2] - HITCH * np.stack([np.cos(p[:, 3]), np.sin(p[:, 3])], 1)
        yq = q[:, :2] - HITCH * np.stack([np.cos(q[:, 3]), np.sin(q[:, 3])], 1)
        tank = np.hypot(*(p[:, :2] - q[:, :2]).T) + R_TANK * np.abs(p[:, 2] - q[:, 2])
        trailer = np.hypot(*(yp - yq).T) + R_TRAILER * np.abs(p[:, 3] - q[:, 3])
        return max(tank.max(), trailer.max()), np.abs((p[:, 2] - p[:, 3]) - (q[:, 2] - q[:, 3])).max()

    ref_pos, ref_ang = point_err(s64, s256)
    pos, ang = point_err(s1, s64)
    log.warning("RK4 defect at dt = %.3f s over %d states: %.3e m, %.3e rad (reference error %.1e m); "
                "RK_EPS = %.1e m (x%.0f), RK_EPS_ANGLE = %.1e rad (x%.0f)", dt, n, pos, ang, ref_pos, sk.RK_EPS,
                sk.RK_EPS / pos, sk.RK_EPS_ANGLE, sk.RK_EPS_ANGLE / ang)
    assert ref_pos < 1e-9 and ref_ang < 1e-9
    assert pos > 0 and 10 * pos <= sk.RK_EPS and 10 * ang <= sk.RK_EPS_ANGLE
    # and a substep twice as long is not covered (why RK_DT_MAX is refused beyond)
    s2, _ = model.advance(s, a, HITCH, 2 * dt, 1, wrap=False)
    s2r, _ = model.advance(s, a, HITCH, 2 * dt / 64, 64, wrap=False)
    assert point_err(s2, s2r)[0] > sk.RK_EPS


# ----------------------------------------------------------------- kernels: margins and end test
def _sp(**over):
    base = dict(k1=2.0, k0=1.0, k1_approach=2.0, k0_approach=1.0, min_z3=1e-6, hitch_bound=math.radians(70),
                hitch_margin=math.radians(1), collision_margin=0.05, workspace_margin=0.05, max_margin=0.5,
                robot_reach=2.0, r_trailer=R_TRAILER, r_tank=R_TANK, rk_eps=sk.RK_EPS, rk_eps_angle=sk.RK_EPS_ANGLE,
                P11=3.2, P12=1.0, P22=1.6, c=0.06, v_x0=0.0, v_y0=0.0, v_gx=1.0, v_gy=1.0, in_x0=0.0, in_y0=0.0,
                in_gx=1.0, in_gy=1.0, max_steps=10, min_steps=0)
    base.update(over)
    return sk.shield_params(**base)


def test_substep_margins_are_floors_or_half_the_motion_bound():
    env = TankTrailerEnv(map="paper")
    p = env.step_params[0]
    rng = np.random.default_rng(3)
    z, a = _random_flat(rng, 300, z3_lo=0.3)
    x, v1 = model.state_from_flat(z, HITCH)
    raised = 0
    for floor in (0.0, 0.05, 0.3):
        sp = _sp(collision_margin=floor, workspace_margin=floor / 2, hitch_margin=floor / 10)[0]
        for i in range(len(z)):
            q = np.append(x[i], v1[i])
            m, mw, mh = sk.substep_margins(q, a[i, 0], a[i, 1], p, sp)
            s_tr, s_tk, d_h = substep_motion_row(z[i, 2], z[i, 3], z[i, 5], a[i, 0], a[i, 1], p["dt"], HITCH,
                                                 R_TRAILER, R_TANK)
            half = 0.5 * max(s_tr, s_tk) + sk.RK_EPS
            assert m == pytest.approx(max(floor, half), rel=1e-9)
            assert mw == pytest.approx(max(floor / 2, half), rel=1e-9)
            assert mh == pytest.approx(max(floor / 10, 0.5 * d_h + sk.RK_EPS_ANGLE), rel=1e-9)
            raised += half > floor
    assert raised > 100       # the computed bound does exceed the default floors on slow, sharp turns


def test_end_test_is_the_ellipsoid_and_v():
    """end_ok against the quadratic form in numpy: inside E and on a V pixel, not outside either."""
    rng = np.random.default_rng(4)
    sp = _sp(v_x0=-2.0, v_y0=-2.0, v_gx=0.5, v_gy=0.5)[0]
    depth = np.full((8, 8), -1, dtype=np.int16)
    depth[2:6, 2:6] = 0
    n_in = n_out = 0
    for _ in range(3000):
        xi = rng.normal(size=4) * 0.07
        y = rng.uniform(-1.5, 1.5, 2)
        e, ed = xi[:2], xi[2:]
        v = sp["P11"] * e @ e + 2 * sp["P12"] * e @ ed + sp["P22"] * ed @ ed
        i, j = int(np.floor((y[0] + 2) / 0.5)), int(np.floor((y[1] + 2) / 0.5))
        in_v = 0 <= i < 8 and 0 <= j < 8 and depth[i, j] >= 0
        want = v <= sp["c"] * (1 - sk.END_SLACK) and in_v
        assert sk.end_ok(y[0], y[1], e[0], e[1], ed[0], ed[1], depth, sp) == want
        n_in += want
        n_out += not want
    assert n_in > 50 and n_out > 50


def test_the_gain_switch_takes_the_certified_gains_on_E_and_the_approach_gains_outside():
    """A11: beta_core_row at the shield's switch level APPROACH_SWITCH·c. For random flat states and field
    values, c is set from the *exact* (rational) level of the float ξ the formula computes: a ξ of E (exact
    level ≤ c) gets the certified input bit for bit, a ξ beyond 1.02·c the approach input bit for bit."""
    from fractions import Fraction

    from followset.controller import beta_core_row, beta_row
    rng = np.random.default_rng(11)
    k1, k0, k1a, k0a = 2.0, 1.0, 5.0, 6.25
    P11, P12, P22 = 3.2, 1.0, 1.6
    out, ref = np.empty(6), np.empty(6)
    seen = {"in": 0, "out": 0}
    for _ in range(400):
        z = np.array([*rng.uniform(-5, 5, 2), rng.uniform(0.3, 3.0), rng.normal(), rng.uniform(-3, 3), rng.normal()])
        f = rng.normal(size=14)
        beta_row(z, f, k1, k0, 1e-6, ref)
        e0, e1, ed0, ed1 = (Fraction(float(v)) for v in ref[2:6])
        exact = (Fraction(P11) * (e0 * e0 + e1 * e1) + 2 * Fraction(P12) * (e0 * ed0 + e1 * ed1)
                 + Fraction(P22) * (ed0 * ed0 + ed1 * ed1))
        for where, c in (("in", math.nextafter(float(exact), math.inf)),     # ξ on E's boundary (exact ≤ c)
                         ("out", float(exact) / 1.02 / sk.APPROACH_SWITCH)):  # ξ beyond 1.02·c
            beta_core_row(z, f, math.cos(z[4]), math.sin(z[4]), k1, k0, k1a, k0a, P11, P12, P22,
                          c * sk.APPROACH_SWITCH, 1e-6, out)
            beta_row(z, f, *((k1, k0) if where == "in" else (k1a, k0a)), 1e-6, ref)
            np.testing.assert_array_equal(out, ref)
            seen[where] += 1
    # and the two inputs differ (the comparison bites)
    beta_row(z, f, k1a, k0a, 1e-6, ref)
    beta_row(z, f, k1, k0, 1e-6, out)
    assert not np.array_equal(out[:2], ref[:2]) and seen == {"in": 400, "out": 400}


def test_approach_gains_are_checked():
    for bad in ({"approach_k1": 0.0}, {"approach_k1": -1.0}, {"approach_k0": math.nan}, {"approach_k1": True},
                {"approach_k1": None}, {"approach_k0": "4"}):
        with pytest.raises(ValueError, match="approach_k"):
            ShieldConfig(**bad)
    assert ShieldConfig(approach_k1=None, approach_k0=None).approach_k1 is None


def test_approach_gains_refused_for_an_error_set_too_small_to_switch_reliably(certs, monkeypatch):
    """A11's check: with MIN_APPROACH_E raised above paper's e_max / (max_speed + v) the shield refuses the
    approach gains, naming the member and e_max; without approach gains the same shield is built."""
    monkeypatch.setattr(sk, "MIN_APPROACH_E", 1.0)
    with pytest.raises(ValueError, match=r"member 'main'.*e_max .* too small for approach gains"):
        FollowSetShield(TankTrailerEnv(map="paper"), certificate=certs["paper"], config=UNPROVED)
    FollowSetShield(TankTrailerEnv(map="paper"), certificate=certs["paper"],
                    config={"approach_k1": None, "approach_k0": None, **UNPROVED})


def test_no_approach_gains_means_the_certified_gains_everywhere(certs):
    """approach_k1/k0 = None: the kernels get the certified pair twice (one β everywhere, as before A11)."""
    sh = FollowSetShield(TankTrailerEnv(map="paper"), certificate=certs["paper"],
                         config={"approach_k1": None, "approach_k0": None, **UNPROVED})
    sp = sh.member.params[0]
    assert (sp["k1_approach"], sp["k0_approach"]) == (sp["k1"], sp["k0"]) == (2.0, 1.0)
    sh = FollowSetShield(TankTrailerEnv(map="paper"), certificate=certs["paper"], config=UNPROVED)
    sp = sh.member.params[0]
    assert (sp["k1_approach"], sp["k0_approach"]) == (ShieldConfig.approach_k1, ShieldConfig.approach_k0)


def test_violation_code_takes_its_margins(certs):
    """The collision / workspace / hitch verdict with margins m against the independent MapGeometry depth:
    COLLISION iff depth < m (or overlap), WORKSPACE iff a corner is within m_w of the walls."""
    spec = load_map("paper")
    geo = MapGeometry(spec)
    geom = kernels.robot_geometry(geo, collision_margin=0.5)
    sp = _sp(robot_reach=geo.reach, hitch_bound=10.0)[0]
    rng = np.random.default_rng(6)
    verts = np.concatenate([np.asarray(p) for p in spec.obstacles])
    P, Pn = np.empty((10, 2)), np.empty((10, 2))
    (wx0, wx1), (wy0, wy1) = spec.workspace
    hits = 0
    for i in range(1500):
        c = verts[rng.integers(len(verts))] + rng.normal(size=2) * 1.5 if i % 2 else \
            rng.uniform([wx0 - 1, wy0 - 1], [wx1 + 1, wy1 + 1])
        q = np.array([c[0], c[1], rng.uniform(-np.pi, np.pi), 0.0, 1.0, 0.0])
        q[3] = q[2] + rng.uniform(-1.2, 1.2)
        m = rng.uniform(0, 0.5)
        code = sk.violation_code(q, sp, geom, P, Pn, m, m, 0.0)
        depth = geo.collision_depth(q[None, :5])[0]
        parts = spec.robot.parts(q[:5])
        corners = np.concatenate([parts["tank"], parts["trailer"]])
        cw = np.min(np.concatenate([corners[:, 0] - wx0, wx1 - corners[:, 0], corners[:, 1] - wy0,
                                    wy1 - corners[:, 1]]))
        if depth < m:
            assert code == sk.COLLISION, (q, m, depth)
            hits += 1
        elif cw < m:
            assert code == sk.WORKSPACE, (q, m, cw)
        else:
            assert code == sk.OK, (q, m, depth, cw)
    assert hits > 100


# ----------------------------------------------------------------- shielded episodes
class _AlwaysOverridden:
    """A shield whose every agent proposal is refused: the robot follows the backup forever (its tail past
    the verified plan is the certificate's claim). Made by making the kernel's verdict a failure."""

    def __init__(self, shield, monkeypatch):
        real = sk.shield_check

        def refuse(*args):
            real(*args)                              # fills out: agent input, the enveloped backup at s
            return sk.NO_CONVERGENCE, 0, 0
        import trailer_env.shield as sh
        monkeypatch.setattr(sh.sk, "shield_check", refuse)
        self.shield = shield


def _episodes(env, policy, n_ep, steps, fine=64, check_continuous=True):
    """Run shielded episodes; every step: applied input in A(z) (independent box test) and produced by
    applied_normalized through the envelope, z3 and z6 in the envelope after the step, and (fine > 0) the
    step re-integrated with ``fine`` substeps of the env model checked with the float geometry at every
    fine substep. Returns counters."""
    base = env.unwrapped
    lim, sim, spec = base.limits, base.sim, base.map_spec
    geo = MapGeometry(spec)
    bound = base.hitch_bound
    cnt = dict(steps=0, interventions=0, outside_set=0, speed_out=0, turn_out=0, fine_violations=0, cost=0,
               min_clearance=np.inf, unverified=0)
    for ep in range(n_ep):
        env.reset(seed=ep)
        policy.reset(ep)
        for _ in range(steps):
            s = base.full_state
            z = base.flat_state
            _, _, term, trunc, info = env.step(policy(env))
            sh = info["shield"]
            a = sh["applied_action"]
            c = sh["applied_normalized"]
            cnt["steps"] += 1
            cnt["interventions"] += sh["intervened"]
            cnt["unverified"] += not sh["verified"]
            cnt["cost"] += info["cost"] > 0
            ok = _agent_set_contains(z, a, lim) and np.all(np.abs(c) <= 1.0)
            if base.flat_mode or sh["intervened"]:
                again = kernels.envelope_row(z[2], z[3], z[5], c[0] * lim.max_jerk, c[1] * lim.max_turn_accel,
                                             lim.min_speed, lim.max_speed, lim.max_accel, lim.max_turn_rate,
                                             lim.envelope_gain)
                ok &= np.allclose(again, a, rtol=1e-12, atol=1e-12)
            cnt["outside_set"] += not ok
            z2 = base.flat_state
            cnt["speed_out"] += not (lim.min_speed - SPEED_TOLERANCE <= z2[2] <= lim.max_speed + SPEED_TOLERANCE)
            cnt["turn_out"] += not abs(z2[5]) <= lim.max_turn_rate + TURN_TOLERANCE
            if check_continuous and fine:
                q = s.copy()
                xs = []
                for _k in range(fine):
                    q, _ = model.advance(q, a, base.hitch, sim.control_period / fine, 1, sim.min_speed,
                                         sim.stall_accel, wrap=False)
                    xs.append(q)
                xs = np.array(xs)
                depth = geo.collision_depth(xs[:, :5])
                bad = (depth < 0) | geo.outside_workspace(xs[:, :5]) | \
                    (np.abs(model.wrap_angle(xs[:, 2] - xs[:, 3])) > bound)
                cnt["fine_violations"] += int(bad.any())
                cnt["min_clearance"] = min(cnt["min_clearance"], float(depth.min()))
            if term or trunc:
                break
    return cnt


def _assert_clean(cnt, label):
    log.warning("%s: %s", label, cnt)
    assert cnt["steps"] > 0
    assert cnt["outside_set"] == 0, label
    assert cnt["speed_out"] == 0 and cnt["turn_out"] == 0, label
    assert cnt["fine_violations"] == 0 and cnt["cost"] == 0, label


@pytest.mark.parametrize("name", ["paper", "harbor", "islands:3"])
def test_applied_inputs_in_the_agent_set_and_continuous_time(name, certs):
    """Short episodes (random, adversarial): applied inputs in A(z), envelope respected, and the 64-substep
    re-integration of every step finds no overlap, workspace exit or hitch beyond the bound."""
    env = FollowSetShield(TankTrailerEnv(map=name), certificate=certs[name], config=UNPROVED)
    assert env.verified == env.proof.tail_proved
    total_iv = 0
    for label, pol in (("random", RandomPolicy(1)), ("adversarial", AdversarialPolicy(name, seed=2))):
        cnt = _episodes(env, pol, 2, 150)
        _assert_clean(cnt, f"{name} {label}")
        total_iv += cnt["interventions"]
    assert total_iv > 0                                          # the shield did act


@pytest.mark.parametrize("name", ["paper", "harbor"])
def test_always_overridden_agent_follows_the_backup(name, certs, monkeypatch):
    """Every step overridden: the backup alone drives (plan, then the certificate's tail) and every applied
    input is the enveloped β, inside A(z), with the continuous-time check clean."""
    env = FollowSetShield(TankTrailerEnv(map=name), certificate=certs[name], config=UNPROVED)
    _AlwaysOverridden(env, monkeypatch)
    cnt = _episodes(env, RandomPolicy(3), 1, 300)
    _assert_clean(cnt, f"{name} always overridden")
    assert cnt["interventions"] == cnt["steps"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "harbor", "islands:3"])
def test_long_campaign_inside_the_envelope(name, monkeypatch):
    """Issue #12 T1/T3 on the shield users get (the default config: the map's family, the members that prove
    their tail): episodes of 1500 steps, random, adversarial and always overridden, every step re-integrated
    with 64 substeps (issue #12: >= 64 per control period); every step verified."""
    env = FollowSetShield(TankTrailerEnv(map=name))                               # no TimeLimit: 1500 steps
    assert all(m.verified for m in env.members)
    for label, pol in (("random", RandomPolicy(5)), ("adversarial", AdversarialPolicy(name, seed=6))):
        cnt = _episodes(env, pol, 1, 1500, fine=64)
        _assert_clean(cnt, f"{name} {label} long")
        assert cnt["unverified"] == 0
    _AlwaysOverridden(env, monkeypatch)
    cnt = _episodes(env, RandomPolicy(7), 1, 1500, fine=64)
    _assert_clean(cnt, f"{name} always overridden long")
    assert cnt["unverified"] == 0


def test_control_period_half_second_refused_then_unverified_still_continuous(certs, caplog):
    """At control_period 0.5 s (the certificate proves 0.1 s) the shield refuses, naming both periods; with
    unverified=True (and substeps keeping the RK4 substep at 0.1 s) it runs, says so, and the 64-substep
    re-integration of every step is still clean thanks to the per-substep margins."""
    cert = certs["paper"]
    h = proof_terms(cert).control_period
    other = 0.5 if h != 0.5 else 0.2
    with pytest.raises(ValueError, match=rf"control_period {h!r} s.*sim.control_period {other!r} s"):
        FollowSetShield(TankTrailerEnv(map="paper", sim={"control_period": other}), certificate=cert,
                        config=UNPROVED)
    n = int(math.ceil(other / sk.RK_DT_MAX - 1e-12))
    caplog.set_level(logging.WARNING, logger="trailer_env.shield")
    env = FollowSetShield(TankTrailerEnv(map="paper", sim={"control_period": other, "substeps": n}),
                          certificate=cert, config={"unverified": True, **UNPROVED})
    warns = [r for r in caplog.records if "UNVERIFIED" in r.getMessage()]
    assert len(warns) == 1 and "A3" in warns[0].getMessage() and "control_period" in warns[0].getMessage()
    assert env.verified is False
    _, info = env.reset(seed=0)
    assert info["shield"]["verified"] is False
    for label, pol in (("random", RandomPolicy(8)), ("adversarial", AdversarialPolicy("paper", seed=9))):
        cnt = _episodes(env, pol, 2, 60)
        _assert_clean(cnt, f"paper h={other} {label}")


def test_long_rk4_substep_is_refused(certs):
    """A2: a substep longer than RK_DT_MAX is refused, naming the substeps that fit."""
    cert = certs["paper"]
    h = proof_terms(cert).control_period
    with pytest.raises(ValueError, match=r"A2: the RK4 substep .* exceeds .*substeps >= \d"):
        FollowSetShield(TankTrailerEnv(map="paper", sim={"control_period": 4 * h}), certificate=cert,
                        config={"unverified": False, **UNPROVED})


# ----------------------------------------------------------------- config checks (design §5)
@pytest.mark.parametrize("key", ["tracking_tolerance", "tracking_rate_tolerance", "viable_margin",
                                 "viable_margin_gain"])
def test_removed_tolerances_are_refused(key, certs):
    msg = "removed in certificate format 2: the end test uses the certificate's error set"
    with pytest.raises(ValueError, match=msg):
        ShieldConfig(**{key: 50.0})
    with pytest.raises(ValueError, match=msg):
        FollowSetShield(TankTrailerEnv(map="paper"), certificate=certs["paper"], config={key: 50.0})


def test_envelope_and_speed_mismatches_are_refused_naming_both(certs, caplog):
    cert = certs["paper"]
    pt = proof_terms(cert)
    want = float(pt.envelope.max_jerk)
    with pytest.raises(ValueError, match=rf"max_jerk = {want!r}.*max_jerk = {want + 1.0!r}"):
        FollowSetShield(TankTrailerEnv(map="paper", limits={"max_jerk": want + 1.0}), certificate=cert,
                        config=UNPROVED)
    bad_speed = pt.speed - pt.error_set.e_max
    with pytest.raises(ValueError, match=r"A10: sim.min_speed"):
        FollowSetShield(TankTrailerEnv(map="paper", sim={"min_speed": bad_speed}), certificate=cert,
                        config=UNPROVED)
    with pytest.raises(ValueError, match="unverified"):
        ShieldConfig(unverified="yes")
    caplog.set_level(logging.WARNING, logger="trailer_env.shield")
    env = FollowSetShield(TankTrailerEnv(map="paper", limits={"max_jerk": want + 1.0},
                                         sim={"min_speed": bad_speed}),
                          certificate=cert, config={"unverified": True, **UNPROVED})
    msg = [r.getMessage() for r in caplog.records if "UNVERIFIED" in r.getMessage()]
    assert len(msg) == 1 and "max_jerk" in msg[0] and "A10" in msg[0]
    assert len(env.assumptions_off) == 2 and not env.verified
    ok = FollowSetShield(TankTrailerEnv(map="paper"), certificate=cert, config=UNPROVED)
    assert ok.assumptions_off == () and ok.verified == pt.tail_proved
    _, info = ok.reset(seed=0)
    _, _, _, _, info = ok.step(np.zeros(2))
    assert info["shield"]["verified"] == ok.verified


# ----------------------------------------------------------------- constant-speed chain rule
def test_constant_speed_chain_rule_matches_the_symbolic_field():
    """constant_speed_row on the base tape's values equals Ψ_v = v·Ψ/|Ψ| built symbolically here (a SympyField
    of the formula, differentiated by sympy: independent of the kernel's chain rule)."""
    import sympy
    v = 1.3
    from followset.fields import Loiter, SympyField, VanDerPol
    for base in (VanDerPol(scale=0.1, speed=0.05), Loiter(center=(3.0, -1.0), radius=8.0, speed=1.5)):
        p1, p2 = base.sympy_psi()
        n = sympy.sqrt(p1**2 + p2**2)
        ref = SympyField(str(sympy.nsimplify(v) * p1 / n), str(sympy.nsimplify(v) * p2 / n))
        y = np.random.default_rng(0).uniform(-12, 12, (300, 2))
        f = base.tape()(y)
        for i in range(len(y)):
            sk.constant_speed_row(f[i], v)
        want = ref.tape()(y)
        np.testing.assert_allclose(f, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())
        np.testing.assert_allclose(np.hypot(f[:, 0], f[:, 1]), v, rtol=1e-12)
