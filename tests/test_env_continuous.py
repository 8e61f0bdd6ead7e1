"""The env's verdict in continuous time (design docs/design/shield_proof.md §4, issue #12 item 3).

* every RK4 substep end is judged (collision, workspace, hitch), not only the period end;
* ``info["swept"]`` is never blind: a 64-substep re-integration of every step finds no violation on a
  step with cost 0 and swept False (random, adversarial and jackknife agents, h = 0.1 and 0.5 s);
* the clearances behind it are lower bounds of the exact distances (shapely) and agree with the
  verdicts of the float geometry (kept consistent with pymunk by tests/test_env_geometry.py);
* velocity-mode inputs go through the flat-mode envelope (one envelope for everybody).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

import trailer_env  # noqa: F401
from followset import model
from followset.controller import TrackingController
from followset.mapspec import load_map
from trailer_env import dynamics, kernels
from trailer_env.env import TankTrailerEnv
from trailer_env.geometry import MapGeometry
from trailer_env.policies import AdversarialPolicy, RandomPolicy
from trailer_env.vector import TankTrailerVectorEnv

FINE = 64          # [-] substeps per control period of the reference re-integration


def _fine_violations(geo: MapGeometry, hitch: float, hitch_bound: float, s0: np.ndarray, a: np.ndarray,
                     h: float) -> np.ndarray:
    """(N,) bool: the held inputs a (N, 2) from states s0 (N, 6), integrated with FINE RK4 substeps over h,
    violate a constraint at some fine substep end (float geometry, independent of the env's checks)."""
    q = np.array(s0, dtype=float)
    bad = np.zeros(len(q), dtype=bool)
    for _ in range(FINE):
        q, _ = model.advance(q, a, hitch, h / FINE, 1, 1e-3, 1.0, wrap=False)
        x = q[:, :5]
        bad |= geo.collision_depth(x) < 0
        bad |= geo.outside_workspace(x)
        bad |= np.abs(model.wrap_angle(x[:, 2] - x[:, 3])) > hitch_bound
    return bad


# ------------------------------------------------------------------ clearances
@pytest.mark.parametrize("name", ["paper", "harbor", "islands:3"])
def test_clearances_are_lower_bounds_and_agree_with_the_verdicts(name):
    spec = load_map(name)
    geo = MapGeometry(spec)
    rg = kernels.robot_geometry(geo)
    body = kernels.check_body(rg)
    rng = np.random.default_rng(3)
    (x0, x1), (y0, y1) = spec.workspace
    n = 600
    verts = np.concatenate([np.asarray(p) for p in spec.obstacles])
    walls = np.array([[x0, y0], [x1, y1]])
    c = np.where(np.arange(n)[:, None] % 3 == 0, rng.uniform([x0, y0], [x1, y1], (n, 2)),
                 np.where(np.arange(n)[:, None] % 3 == 1, verts[rng.integers(len(verts), size=n)],
                          walls[rng.integers(2, size=n)]) + rng.normal(scale=1.5, size=(n, 2)))
    x = np.column_stack([c, rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), np.ones(n)])
    x[:, 3] = x[:, 2] + rng.uniform(-1.6, 1.6, n)                 # hitch angles on both sides of the bound
    out = np.empty((n, len(kernels.CLEAR_ROWS)))
    pad = 0.85
    kernels.clearance_kernel(np.ascontiguousarray(x), body, pad, rg.points, rg.normals, rg.starts, rg.bboxes,
                             spec.hitch_bound, out)
    # the verdicts: exactly those of the float geometry
    depth = geo.collision_depth(x)
    np.testing.assert_array_equal(out[:, :3].min(axis=1) < 0, depth < 0)
    np.testing.assert_array_equal(out[:, 3:5].min(axis=1) < 0, geo.outside_workspace(x))
    np.testing.assert_array_equal(out[:, 5] < 0, np.abs(model.wrap_angle(x[:, 2] - x[:, 3])) > spec.hitch_bound)
    assert 20 < (depth < 0).sum() < n - 20 and 20 < (out[:, 3:5].min(axis=1) < 0).sum() < n - 20
    # lower bounds of the exact Euclidean distances (shapely), where nothing overlaps
    obstacles = shapely.union_all([Polygon(p) for p in spec.obstacles])
    box = Polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    checked = 0
    for i in range(n):
        parts = spec.robot.parts(x[i])
        shapes = (Polygon(parts["tank"]), Polygon(parts["trailer"]), LineString(parts["hitch"]))
        for k, shp in enumerate(shapes):
            d = shp.distance(obstacles)
            if d > 0:
                assert out[i, k] <= d + 1e-9, (i, k, out[i, k], d)
                checked += 1
        for k, shp in ((3, shapes[0]), (4, shapes[1])):
            if box.contains(shp):
                assert out[i, k] == pytest.approx(shp.exterior.distance(box.exterior), abs=1e-9)
    assert checked > n


# ------------------------------------------------------------------ never blind
def _single_env_episodes(map_name: str, h: float, policy: str, seeds, steps: int):
    env = gym.make("TankTrailer-v0", map=map_name, sim={"control_period": h}, terminate_on_violation=False)
    u = env.unwrapped
    geo = MapGeometry(u.map_spec)
    pol = RandomPolicy(0) if policy == "random" else AdversarialPolicy(map_name, seed=0)
    rows = []             # (cost > 0, swept, fine violation)
    for seed in seeds:
        env.reset(seed=seed)
        pol.reset(seed)
        S, A, info_rows = [], [], []
        for _ in range(steps):
            s0, z0 = u.full_state, u.flat_state
            act = np.clip(np.asarray(pol(env), dtype=float), -1, 1)
            S.append(s0)
            A.append(dynamics.flat_input(s0[None], act[None], "flat", u.limits, u.hitch, z=z0[None])[0])
            _, _, te, tr, info = env.step(act)
            info_rows.append((info["cost"] > 0, bool(info["swept"])))
            if te or tr:
                break
        fine = _fine_violations(geo, u.hitch, u.hitch_bound, np.array(S), np.array(A), h)
        rows += [(c, sw, f) for (c, sw), f in zip(info_rows, fine)]
    return np.array(rows, dtype=bool).reshape(-1, 3)


@pytest.mark.parametrize("h", [0.1, 0.5])
def test_swept_is_never_blind_single_env(h):
    """Every step whose fine re-integration violates a constraint has cost > 0 or swept (issue #12's
    seed-4000 adversarial episode included)."""
    steps = int(round(60 / h))
    r = np.concatenate([_single_env_episodes("paper", h, "adversarial", [4000, 4001, 4002], steps),
                        _single_env_episodes("harbor", h, "random", [7, 8], steps)])
    cost, swept, fine = r.T
    missed = fine & ~cost & ~swept
    assert not missed.any(), f"{missed.sum()} steps violate between the checks unflagged"
    assert fine.sum() >= 5                                    # the test sees violations at all
    assert (~cost).sum() > 0.5 * len(r)
    assert swept[~cost].mean() < 0.25                         # not trivially conservative
    assert (fine & ~cost).sum() >= 3                          # violations only between the checks exist


@pytest.mark.parametrize("h, map_name", [(0.1, "harbor"), (0.5, "paper"), (0.5, "islands:3")])
def test_swept_is_never_blind_vector_env(h, map_name):
    """The native vector env's flag against the batched 64-substep re-integration: random and jackknife
    actions (slow speed, full turn: the hitch attack), 24 robots."""
    N = 24
    env = TankTrailerVectorEnv(N, map=map_name, sim={"control_period": h}, terminate_on_violation=False)
    geo = env.geometry
    rng = np.random.default_rng(0)
    env.reset(seed=100)
    turn = np.where(np.arange(N) % 2 == 0, 1.0, -1.0)
    tot = {"fine": 0, "fine_free": 0, "free": 0, "swept_free": 0}
    for t in range(int(round(20 / h))):
        jack = (t // int(round(3 / h))) % 2 == 1
        act = np.where((np.arange(N) % 3 == 0)[:, None] & jack, np.stack([-np.ones(N), turn], 1),
                       rng.uniform(-1, 1, (N, 2)))
        s0 = env._s.copy()
        a = dynamics.flat_input(s0, act, "flat", env.limits, env.hitch, z=env._z.copy())
        _, _, te, tr, info = env.step(act)
        fine = _fine_violations(geo, env.hitch, env.map_spec.hitch_bound, s0, a, h)
        cost, swept = info["cost"] > 0, info["swept"]
        assert not (fine & ~cost & ~swept).any(), (t, np.nonzero(fine & ~cost & ~swept))
        tot["fine"] += fine.sum()
        tot["fine_free"] += (fine & ~cost).sum()
        tot["free"] += (~cost).sum()
        tot["swept_free"] += (swept & ~cost).sum()
        if (te | tr).any():
            break
    assert tot["fine"] >= 5 and tot["swept_free"] < 0.5 * tot["free"], tot


def test_issue_seed_4000_between_samples_is_flagged():
    """Issue #12 §3: at h = 0.5 the adversary (seed 4000) violates between samples; every such step
    (cost 0 at the checks, violation in the 64-substep re-integration) carries swept."""
    r = _single_env_episodes("paper", 0.5, "adversarial", [4000], 200)
    cost, swept, fine = r.T
    between = fine & ~cost
    assert np.all(swept[between])
    assert np.all(cost | swept | ~fine)


# ------------------------------------------------------------------ intermediate substeps
def _hitch_excursion_env(substeps: int) -> tuple[TankTrailerEnv, float]:
    """A start whose held input drives the hitch angle past the bound mid-period and back (h = 1.5 s).

    z3 = 1.8 m/s, z4 = −4 m/s², z6 = 1 rad/s: the envelope answers a zero action with a1 = 5.4 m/s³
    (restoring z4 toward acc_lo = −1.3 m/s²) and a2 = 0, so z3(t) = 1.8 − 4t + 2.7t² dips to 0.32 m/s at
    t = 0.74 s: δ = atan(ℓ·z6/z3) peaks at 72° (> 70°) there, near the second of 4 substep ends (0.75 s),
    and is 29° at both ends of the period."""
    env = TankTrailerEnv(map="paper", sim={"control_period": 1.5, "substeps": substeps},
                         terminate_on_violation=False)
    z = np.array([[-20.0, 20.0, 1.8, -4.0, 0.3, 1.0]])
    x, v1 = model.state_from_flat(z, env.hitch)
    env.reset(seed=0, options={"state": np.concatenate([x[0], v1])})
    return env, float(np.degrees(abs(env.state[2] - env.state[3])))


def test_intermediate_substep_violation_is_costed_and_swept():
    env4, d0 = _hitch_excursion_env(4)
    env1, _ = _hitch_excursion_env(1)
    assert d0 < 35
    s0 = env4.full_state
    a = dynamics.flat_input(s0[None], np.zeros((1, 2)), "flat", env4.limits, env4.hitch)
    assert a[0, 0] > 0 and a[0, 1] == 0.0
    # independent float check: the fine re-integration crosses the bound mid-period, not at its end
    q, peak = s0[None].copy(), 0.0
    for k in range(FINE):
        q, _ = model.advance(q, a, env4.hitch, 1.5 / FINE, 1, 1e-3, 1.0, wrap=False)
        peak = max(peak, abs(float(model.wrap_angle(q[0, 2] - q[0, 3]))))
    end = abs(float(model.wrap_angle(q[0, 2] - q[0, 3])))
    assert peak > env4.hitch_bound > end + 0.5
    _, _, _, _, i4 = env4.step(np.zeros(2))
    _, _, _, _, i1 = env1.step(np.zeros(2))
    # the period end alone sees nothing; the substep end at t = 0.75 s does, and both know they may be blind
    assert i1["costs"]["hitch"] == 0.0 and i1["cost"] == 0.0 and i1["swept"]
    assert i4["costs"]["hitch"] == 1.0 and i4["cost"] == 1.0 and i4["swept"]
    assert abs(float(model.wrap_angle(env4.state[2] - env4.state[3]))) < env4.hitch_bound - 0.5
    # the same in the native vector env (every substep end by the compiled geometry)
    for substeps, expect in ((4, 1.0), (1, 0.0)):
        venv = TankTrailerVectorEnv(1, map="paper", sim={"control_period": 1.5, "substeps": substeps},
                                    terminate_on_violation=False)
        venv.reset(seed=0)
        venv._s[0] = s0
        venv._z[0] = model.flat_from_state(s0[None, :5], s0[None, 5], venv.hitch)[0]
        g = venv._robot_geometry
        kernels.clearance_kernel(np.ascontiguousarray(s0[None, :5]), venv._body, 1.0, g.points, g.normals,
                                 g.starts, g.bboxes, venv.map_spec.hitch_bound, venv._clear)
        _, _, _, _, info = venv.step(np.zeros((1, 2)))
        assert info["costs"]["hitch"][0] == expect and info["swept"][0]


# ------------------------------------------------------------------ the checks change nothing else
@pytest.mark.parametrize("substeps", [1, 4])
def test_checks_keep_the_trajectory_and_determinism(substeps):
    """The checked substeps are the same arithmetic as one advance_row call over all substeps (bitwise),
    and the same seed gives the same episode, flags included."""
    def episode():
        env = gym.make("TankTrailer-v0", map="harbor", sim={"substeps": substeps}, terminate_on_violation=False)
        env.reset(seed=21)
        u = env.unwrapped
        rng = np.random.default_rng(5)
        rows, states = [], []
        for _ in range(120):
            s0, z0 = u.full_state, u.flat_state
            act = rng.uniform(-1, 1, 2)
            a = dynamics.flat_input(s0[None], act[None], "flat", u.limits, u.hitch, z=z0[None])
            ref, _ = model.advance(s0[None], a, u.hitch, u.sim.dt, substeps, u.sim.min_speed, u.sim.stall_accel,
                                   wrap=True)
            obs, r, te, tr, info = env.step(act)
            np.testing.assert_array_equal(u.full_state, ref[0])
            rows.append((obs.tobytes(), r, info["cost"], info["swept"]))
            states.append(u.full_state)
        return rows, np.array(states)
    r1, s1 = episode()
    r2, s2 = episode()
    assert r1 == r2
    np.testing.assert_array_equal(s1, s2)


def test_native_vector_swept_equals_single_env():
    N, kw = 4, {"map": "paper", "sim": {"control_period": 0.5}, "max_episode_steps": 30}
    sync = gym.make_vec("TankTrailer-v0", num_envs=N, vectorization_mode="sync", **kw)
    native = gym.make_vec("TankTrailer-v0", num_envs=N, vectorization_mode="vector_entry_point", **kw)
    sync.reset(seed=3)
    native.reset(seed=3)
    rng = np.random.default_rng(2)
    n_swept = 0
    for _ in range(60):
        a = rng.uniform(-1, 1, (N, 2)).astype(np.float32)
        i1, i2 = sync.step(a)[4], native.step(a)[4]
        if "swept" in i1:
            m = i1["_swept"]
            np.testing.assert_array_equal(m, i2["_swept"])
            np.testing.assert_array_equal(i1["swept"][m], i2["swept"][m])
            n_swept += int(i1["swept"][m].sum())
    assert n_swept > 0


def test_stored_clearance_stays_a_lower_bound():
    """The clearance carried from step to step (measured, or advanced by the motion bounds on the fast
    path) never exceeds the exact distance (shapely) nor the measured wall slack and hitch margin."""
    env = TankTrailerEnv(map="islands:3", sim={"control_period": 0.2, "substeps": 2}, terminate_on_violation=False)
    env.reset(seed=1)
    spec = env.map_spec
    obstacles = shapely.union_all([Polygon(p) for p in spec.obstacles])
    rng = np.random.default_rng(4)
    g = kernels.robot_geometry(MapGeometry(spec))
    out = np.empty((1, 6))
    n_fast = 0
    for _ in range(300):
        env.step(rng.uniform(-1, 1, 2))
        kernels.clearance_kernel(np.ascontiguousarray(env.state[None]), env._body,
                                 float(env.step_params[0]["clearance_pad"]), g.points, g.normals, g.starts,
                                 g.bboxes, env.hitch_bound, out)
        c = env._clear[0]
        assert np.all(c[3:] <= out[0, 3:] + 1e-12), (c, out[0])
        n_fast += bool(np.any(c[3:] < out[0, 3:] - 1e-9))         # carried by the motion bounds
        parts = spec.robot.parts(env.state)
        for k, shp in enumerate((Polygon(parts["tank"]), Polygon(parts["trailer"]), LineString(parts["hitch"]))):
            assert c[k] <= shp.distance(obstacles) + 1e-9, (k, c[k], shp.distance(obstacles))
    assert n_fast > 50


# ------------------------------------------------------------------ one envelope for everybody
def test_velocity_mode_inputs_are_in_the_agents_set():
    """Velocity-mode inputs: envelope(z, clip(β)) (β from the tracking controller, computed here), hence in
    A(z): |a1| ≤ max_jerk and |a2| ≤ max_turn_accel unless the envelope's band itself lies beyond them.
    Before v0.1 about 7% of random velocity actions applied |a2| up to 2.2 rad/s² (> 1)."""
    env = TankTrailerVectorEnv(32, action_mode="velocity", terminate_on_violation=False)
    lim = env.limits
    rng = np.random.default_rng(8)
    env.reset(seed=2)
    g = lim.envelope_gain
    n_clipped = 0
    for _ in range(150):
        act = rng.uniform(-1, 1, (32, 2))
        s, z = env._s.copy(), env._z.copy()
        a = dynamics.flat_input(s, act, "velocity", lim, env.hitch, z=z)
        ctrl = TrackingController(dynamics.ConstantField(dynamics.velocity_command(s, act, lim)),
                                           hitch=env.hitch, k1=lim.tracking_k1, k0=lim.tracking_k0)
        beta, _ = ctrl(z, on_singular="flag")
        # the envelope's band, independently (ActionLimits: z3 in [min, max], |z4| <= A, |z6| <= ω)
        k = 0.5 * g
        acc_hi = np.minimum(lim.max_accel, k * (lim.max_speed - z[:, 2]))
        acc_lo = np.maximum(-lim.max_accel, k * (lim.min_speed - z[:, 2]))
        acc_hi = np.maximum(acc_hi, acc_lo)
        lo1, hi1 = g * (acc_lo - z[:, 3]), g * (acc_hi - z[:, 3])
        lo2, hi2 = g * (-lim.max_turn_rate - z[:, 5]), g * (lim.max_turn_rate - z[:, 5])
        want1 = np.clip(np.clip(beta[:, 0], -lim.max_jerk, lim.max_jerk), lo1, hi1)
        want2 = np.clip(np.clip(beta[:, 1], -lim.max_turn_accel, lim.max_turn_accel), lo2, hi2)
        np.testing.assert_allclose(a, np.stack([want1, want2], 1), atol=1e-12)
        inside = ((lo1 <= lim.max_jerk) & (hi1 >= -lim.max_jerk) & (lo2 <= lim.max_turn_accel)
                  & (hi2 >= -lim.max_turn_accel))
        assert np.all(np.abs(a[inside, 0]) <= lim.max_jerk + 1e-12)
        assert np.all(np.abs(a[inside, 1]) <= lim.max_turn_accel + 1e-12)
        n_clipped += int((np.abs(beta[:, 1]) > lim.max_turn_accel).sum())
        env.step(act)
    assert n_clipped > 0                       # the clip acted (the test would pass on unclipped code otherwise)


def test_velocity_mode_single_env_applies_the_enveloped_input():
    env = TankTrailerEnv(map="paper", action_mode="velocity", sim={"substeps": 2})
    env.reset(seed=6)
    rng = np.random.default_rng(1)
    for _ in range(60):
        s0, z0 = env.full_state, env.flat_state
        act = rng.uniform(-1, 1, 2)
        a = dynamics.flat_input(s0[None], act[None], "velocity", env.limits, env.hitch, z=z0[None])
        ref, _ = model.advance(s0[None], a, env.hitch, env.sim.dt, 2, env.sim.min_speed, env.sim.stall_accel,
                               wrap=True)
        _, _, te, tr, _ = env.step(act)
        np.testing.assert_array_equal(env.full_state, ref[0])
        if te or tr:
            break


@pytest.mark.parametrize("map_name", ["harbor", "islands:3"])
def test_period_end_verdict_is_pymunks(map_name):
    """With substeps = 1 the costs are pymunk's verdict at the period end, also where the compiled
    clearances spare the pymunk query (env.PYMUNK_SKIP_CLEARANCE)."""
    env = gym.make("TankTrailer-v0", map=map_name, terminate_on_violation=False)
    u = env.unwrapped
    pol = AdversarialPolicy(map_name, seed=1)
    n_coll = n_ws = 0
    for seed in (0, 1):
        env.reset(seed=seed)
        pol.reset(seed)
        for _ in range(400):
            _, _, te, tr, info = env.step(pol(env))
            w = u._world
            assert info["costs"]["collision"] == float(w.collides())
            assert info["costs"]["workspace"] == float(w.outside_workspace())
            n_coll += w.collides()
            n_ws += w.outside_workspace()
            if te or tr:
                break
    assert n_coll > 0
