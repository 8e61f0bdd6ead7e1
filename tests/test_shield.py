"""The follow-set shield: its compiled pieces against independent references, its API, and its guarantee
on short runs (the 1000 + 200 episode campaigns are in test_shield_campaign.py)."""

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import trailer_env  # noqa: F401
from followset import model
from followset.certificate import CertificateError, cached_certificate
from followset.controller import TrackingController, beta_row
from followset.fields import Loiter, SympyField, VanDerPol
from followset.mapspec import load_map
from trailer_env import kernels, shield_kernels as sk
from trailer_env.env import TankTrailerEnv
from trailer_env.geometry import MapGeometry
from trailer_env.policies import AdversarialPolicy, RandomPolicy
from trailer_env.shield import FollowSetShield, depth_raster, make_env
from trailer_env.world import World

FIELDS = [VanDerPol(scale=0.1, speed=0.05), VanDerPol(mu=2.0, scale=0.5, center=(1.0, -2.0)),
          Loiter(center=(3.0, -1.0), radius=8.0, speed=1.5), Loiter(center=(0.0, 0.0), radius=5.0, clockwise=True),
          SympyField("y2 + 0.1*sin(y1)", "-y1 + exp(-y2**2/50)*y2")]


#: the shield config of the tests on paper's own certificate: its Van der Pol backup does not prove its tail, so the
#: default shield (proved_only=True) refuses it; these tests exercise the shield's mechanics on it (explicit opt-in)
UNPROVED = {"proved_only": False}


@pytest.fixture(scope="module")
def paper_cert():
    return cached_certificate(load_map("paper"))


@pytest.fixture()
def shielded(paper_cert):
    return FollowSetShield(TankTrailerEnv(map="paper"), certificate=paper_cert, config=UNPROVED)


def _sp(**over):
    """A SHIELD_PARAMS record for kernel tests (every field named; ``over`` replaces some)."""
    base = dict(k1=2.0, k0=1.0, k1_approach=2.0, k0_approach=1.0, min_z3=1e-6, hitch_bound=1.2, hitch_margin=0.0,
                collision_margin=0.0, workspace_margin=0.0, max_margin=0.0, robot_reach=0.0, r_trailer=1.0,
                r_tank=0.6, rk_eps=sk.RK_EPS, rk_eps_angle=sk.RK_EPS_ANGLE, P11=3.0, P12=1.0, P22=2.0, c=0.05,
                v_x0=0.0, v_y0=0.0, v_gx=1.0, v_gy=1.0, in_x0=0.0, in_y0=0.0, in_gx=1.0, in_gy=1.0, max_steps=0,
                min_steps=0)
    base.update(over)
    return sk.shield_params(**base)


# ----------------------------------------------------------------- compiled pieces
@pytest.mark.parametrize("field", FIELDS, ids=lambda f: type(f).__name__)
def test_tape_equals_the_numpy_field(field):
    y = np.random.default_rng(0).normal(size=(500, 2)) * 12
    ref = np.concatenate([field(y), field.jacobian(y).reshape(-1, 4), field.hessian(y).reshape(-1, 8)], axis=1)
    np.testing.assert_allclose(field.tape()(y), ref, rtol=1e-12, atol=1e-12)


def test_tape_rejects_bad_points():
    with pytest.raises(ValueError, match="shape"):
        FIELDS[0].tape()(np.zeros((3, 3)))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=6, max_size=6), st.floats(0.3, 3.0))
def test_beta_imposes_the_error_dynamics(zs, z3):
    """Independent check of β: with a = β(z), the third derivative of y from the flat system (6)
    makes ë + k1·ė + k0·e = 0, ë computed by finite differences along ż = (6)."""
    field = FIELDS[1]
    z = np.array([zs[0] * 4, zs[1] * 4, z3, zs[2], zs[3], zs[4] * 0.3])
    ctrl = TrackingController(field, k1=2.0, k0=1.0)
    a = ctrl(z)[0]

    def errors(zz):
        return np.concatenate(ctrl.errors(zz))

    def zdot(zz):
        return np.array([zz[2] * math.cos(zz[4]), zz[2] * math.sin(zz[4]), zz[3], a[0], zz[5], a[1]])  # eq. (6)

    h = 1e-5
    ed_num = (errors(z + h * zdot(z)) - errors(z - h * zdot(z))) / (2 * h)     # d/dt (e, ė)
    e, ed = ctrl.errors(z)
    np.testing.assert_allclose(ed_num[:2], ed, atol=1e-5 * (1 + np.abs(ed).max()))
    np.testing.assert_allclose(ed_num[2:] + 2.0 * ed + 1.0 * e, 0.0, atol=1e-4 * (1 + np.abs(ed_num).max()))


def test_beta_row_flags_the_singular_speed():
    out = np.empty(6)
    f = np.zeros(14)
    assert beta_row(np.array([0, 0, 0.0, 0, 0, 0]), f, 2.0, 1.0, 1e-6, out)
    assert out[0] == 0 and out[1] == 0


@pytest.mark.parametrize("name", ["paper", "harbor", "islands:3"])
def test_rollout_geometry_matches_pymunk(name):
    """The shield's violation test (margin 0) against pymunk's collision and workspace answers,
    on random states, many of them near or inside obstacles."""
    spec = load_map(name)
    geo = MapGeometry(spec)
    world = World(spec)
    rng = np.random.default_rng(1)
    geom = kernels.robot_geometry(geo)                                              # no margins
    sp = _sp(hitch_bound=10.0, robot_reach=geo.reach)[0]                            # hitch bound 10 rad: never
    P, Pn = np.empty((10, 2)), np.empty((10, 2))
    (x0, x1), (y0, y1) = spec.workspace
    verts = np.concatenate([np.asarray(p) for p in spec.obstacles])
    n_hit = {"collision": 0, "workspace": 0}
    for i in range(3000):
        if i % 2:
            c = verts[rng.integers(len(verts))] + rng.normal(size=2) * 1.5      # near an obstacle
        else:
            c = rng.uniform([x0 - 1, y0 - 1], [x1 + 1, y1 + 1])
        x = np.array([c[0], c[1], rng.uniform(-np.pi, np.pi), 0.0, 1.0, 0.0])
        x[3] = x[2] + rng.uniform(-1.2, 1.2)
        code = sk.violation_code(x, sp, geom, P, Pn, 0.0, 0.0, 0.0)
        world.set_state(x[:5])
        coll, out = world.collides(), world.outside_workspace()
        if coll:
            assert code == sk.COLLISION, (name, x)
            n_hit["collision"] += 1
        elif out:
            assert code == sk.WORKSPACE, (name, x)
            n_hit["workspace"] += 1
        else:
            assert code == sk.OK, (name, x, code)
    assert n_hit["collision"] > 100 and n_hit["workspace"] > 50


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.5, 0.95))
def test_depth_raster_is_sound(seed, density):
    """A point of a pixel of depth d is at least d·min(gx, gy) inside the union of the boxes (sampled square)."""
    rng = np.random.default_rng(seed)
    root = np.array([[-4.0, 4.0], [-2.0, 6.0]])
    n = 16
    g = (root[:, 1] - root[:, 0]) / n
    cells = []
    for i in range(n):
        for j in range(n):
            if rng.random() < density:
                cells.append([[root[0, 0] + i * g[0], root[0, 0] + (i + 1) * g[0]],
                              [root[1, 0] + j * g[1], root[1, 0] + (j + 1) * g[1]]])
    cells = np.array(cells).reshape(-1, 2, 2)
    depth, gx0, gy0, gx, gy = depth_raster(cells, root)
    for i, j in zip(*np.nonzero(depth >= 0)):
        m = depth[i, j] * min(gx, gy)
        p = np.array([gx0 + (i + rng.random()) * gx, gy0 + (j + rng.random()) * gy])
        q = np.concatenate([p + rng.uniform(-m, m, size=(40, 2)), p + m * np.array([[1, 1], [-1, -1], [1, -1]])])
        inside = np.any(np.all((cells[None, :, :, 0] <= q[:, None]) & (q[:, None] <= cells[None, :, :, 1]),
                               axis=2), axis=1)
        assert inside.all(), (i, j, depth[i, j])
    if len(cells):
        assert (depth >= 0).sum() > 0


def test_chebyshev_depth_matches_brute_force():
    rng = np.random.default_rng(5)
    for density in (0.02, 0.1, 0.4):
        bad = (rng.random((37, 23)) < density).astype(np.int64)
        out = np.empty(bad.shape, dtype=np.int16)
        sk.chebyshev_depth(bad, out)
        pad = np.pad(bad, 40, constant_values=1)
        for i in range(bad.shape[0]):
            for j in range(bad.shape[1]):
                k = -1
                while not pad[40 + i - k - 1:40 + i + k + 2, 40 + j - k - 1:40 + j + k + 2].any():
                    k += 1
                assert out[i, j] == k, (i, j, out[i, j], k)


def test_enveloped_backup_is_the_agents_envelope():
    """The backup's input goes through the same envelope as an agent's: enveloped_backup(z, β) equals
    envelope_row(z, clip(β)) and its normalized action c asks for the same input in flat mode."""
    p = TankTrailerEnv(map="paper").step_params[0]
    rng = np.random.default_rng(2)
    for _ in range(2000):
        z3, z4, z6 = rng.uniform(0.2, 3.5), rng.uniform(-2, 2), rng.uniform(-1.5, 1.5)
        b1, b2 = rng.normal(size=2) * 5
        a1, a2, c0, c1 = sk.enveloped_backup(z3, z4, z6, b1, b2, p)
        u = (np.clip(b1, -p["max_jerk"], p["max_jerk"]), np.clip(b2, -p["max_turn_accel"], p["max_turn_accel"]))
        ref = kernels.envelope_row(z3, z4, z6, u[0], u[1], p["min_speed"], p["max_speed"], p["max_accel"],
                                   p["max_turn_rate"], p["envelope_gain"])
        assert (a1, a2) == ref
        assert abs(c0) <= 1 and abs(c1) <= 1
        again = kernels.envelope_row(z3, z4, z6, c0 * p["max_jerk"], c1 * p["max_turn_accel"], p["min_speed"],
                                     p["max_speed"], p["max_accel"], p["max_turn_rate"], p["envelope_gain"])
        np.testing.assert_allclose(again, ref, rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------- the wrapper
def test_make_and_info(paper_cert, tmp_path):
    env = gym.make("TankTrailer-v0", map="paper", shield=True)
    assert env.spec.max_episode_steps == 600
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info["shield"]["plan_steps"] >= 0
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    sh = info["shield"]
    assert set(sh) >= {"intervened", "agent_action", "applied_action", "applied_normalized", "reason", "time",
                       "verified"}
    assert sh["agent_action"].shape == (2,) and sh["applied_action"].shape == (2,)
    assert sh["applied_normalized"].shape == (2,) and np.all(np.abs(sh["applied_normalized"]) <= 1)
    assert isinstance(sh["verified"], bool)
    assert {"intervention", "follow_set", "progress", "collision"} <= set(info["rewards"])
    assert r == pytest.approx(sum(info["rewards"].values()))
    assert env.observation_space.contains(obs)


def test_default_shield_holds_only_proved_backups_and_refuses_an_unproved_one(paper_cert, caplog):
    """A12 (ShieldConfig.proved_only, default True): paper's own certificate does not prove its tail, so the default
    shield refuses it, naming the backup, its reason and the opt-in; with the family (the default) the Van der Pol
    member is left out and every step is verified; proved_only=False takes it with a WARNING and verified False."""
    import logging
    assert paper_cert.manifest["tail"]["proved"] is False                       # the premise
    for build in (lambda: FollowSetShield(TankTrailerEnv(map="paper"), certificate=paper_cert),
                  lambda: make_env(map="paper", shield={"family": False})):
        with pytest.raises(ValueError, match=r"no backup of map 'paper' proves its tail.*main: the tail proof "
                                             r".*shield=\{'proved_only': False\}") as exc:
            build()
    assert "family" in str(exc.value)                   # family=False: the message points at the family too
    env = gym.make("TankTrailer-v0", map="paper", shield=True, terminate_on_violation=False)
    sh = env.get_wrapper_attr("members")
    assert "main" not in [m.name for m in sh] and sh and all(m.verified for m in sh)
    adv = AdversarialPolicy("paper", seed=2)
    env.reset(seed=2)
    adv.reset(2)
    for _ in range(200):
        _, _, term, trunc, info = env.step(adv(env))
        assert info["shield"]["verified"] is True and info["shield"]["backup"] != "main" and info["cost"] == 0
        if term or trunc:
            env.reset()
    caplog.set_level(logging.WARNING, logger="trailer_env.shield")
    opt_in = FollowSetShield(TankTrailerEnv(map="paper"), certificate=paper_cert, config=UNPROVED)
    assert any("does not prove the tail" in r.getMessage() for r in caplog.records)
    _, info = opt_in.reset(seed=0)
    _, _, _, _, info = opt_in.step(np.zeros(2))
    assert opt_in.verified is False and info["shield"]["verified"] is False


def test_reset_is_verified_and_deterministic(shielded):
    for seed in range(5):
        shielded.reset(seed=seed)
        status, _ = shielded.verify_backup(shielded.unwrapped.full_state)
        assert status == "verified"

    def episode():
        pol = RandomPolicy(7)
        obs, _ = shielded.reset(seed=11)
        out = [obs]
        for _ in range(150):
            obs, r, *_ , info = shielded.step(pol(shielded))
            out.append(np.append(obs, [r, info["shield"]["intervened"]]))
        return out

    a, b = episode(), episode()
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)


def _backup_controller(shield, s) -> TrackingController:
    """The tracking controller the shield's backup applies at state s (A11), computed independently of the
    kernels: the certified gains where ξᵀ(P⊗I₂)ξ ≤ 1.01·c (E of the certificate in use), the config's approach
    gains elsewhere."""
    base = shield.unwrapped
    lim, cfg, es = base.limits, shield.config, shield.proof.error_set
    ctrl = TrackingController(shield.field, hitch=base.hitch, k1=lim.tracking_k1, k0=lim.tracking_k0)
    e, ed = ctrl.errors(model.flat_from_state(s[:5], s[5], base.hitch))
    level = es.P11 * (e @ e) + 2 * es.P12 * (e @ ed) + es.P22 * (ed @ ed)
    if level <= 1.01 * es.c or cfg.approach_k1 is None:
        return ctrl
    return TrackingController(shield.field, hitch=base.hitch, k1=cfg.approach_k1, k0=cfg.approach_k0)


def test_accepted_step_is_what_the_shield_simulated(shielded):
    """Accepted: the env lands exactly where the shield's rollout started (same kernel, bit for bit);
    overridden: the applied input is the backup β at the state (its gains chosen by ξ, A11)."""
    base = shielded.unwrapped
    pol = RandomPolicy(0)
    shielded.reset(seed=0)
    p = base.step_params[0]
    seen = {True: 0, False: 0}
    for _ in range(300):
        s = base.full_state
        a = pol(shielded)
        _, _, term, trunc, info = shielded.step(a)
        sh = info["shield"]
        ref, _ = model.advance(s, sh["applied_action"], base.hitch, base.sim.dt, base.sim.substeps,
                               base.sim.min_speed, base.sim.stall_accel, wrap=True)
        np.testing.assert_array_equal(base.full_state, ref)
        if sh["intervened"]:
            # the backup β at s, applied through the agent's envelope (design S7): envelope(z, clip(β))
            beta = _backup_controller(shielded, s).action(s)
            z = model.flat_from_state(s[:5], s[5], base.hitch)
            want = kernels.envelope_row(z[2], z[3], z[5], np.clip(beta[0], -p["max_jerk"], p["max_jerk"]),
                                        np.clip(beta[1], -p["max_turn_accel"], p["max_turn_accel"]),
                                        p["min_speed"], p["max_speed"], p["max_accel"], p["max_turn_rate"],
                                        p["envelope_gain"])
            np.testing.assert_allclose(sh["applied_action"], want, rtol=1e-12, atol=1e-12)
            assert sh["reason"]
        else:
            np.testing.assert_array_equal(sh["applied_action"], sh["agent_action"])
            assert sh["reason"] == ""
        # the follow_set term (the kernel's lookup on accepted steps) is the INSIDE test of the state reached
        assert (info["rewards"]["follow_set"] == 0.0) == shielded.in_follow_set(base.flat_state)
        seen[sh["intervened"]] += 1
        if term or trunc:
            shielded.reset()
    assert seen[True] > 0 and seen[False] > 0


def test_no_violation_under_attack_short(shielded):
    """Adversarial and random actions for a few episodes: never a violation, and the attack does
    violate without the shield (the campaign test has the full counts)."""
    adv = AdversarialPolicy("paper", seed=1)
    plain = TankTrailerEnv(map="paper")
    for env, shield in ((shielded, True), (plain, False)):
        violations = 0
        for ep in range(3):
            env.reset(seed=ep)
            adv.reset(ep)
            for _ in range(400):
                _, _, term, _, info = env.step(adv(env))
                violations += info["cost"] > 0
                if term:
                    break
        assert (violations == 0) if shield else (violations > 0)


def test_bad_inputs(shielded, paper_cert):
    shielded.reset(seed=0)
    s = shielded.unwrapped.full_state
    n0 = (shielded._n_steps, shielded._n_interventions)
    # lists go through check_action, float arrays through the kernel (NON_FINITE in phase 0, then check_action's
    # message): both refuse NaN/inf before anything changes
    for bad in ([np.nan, 0.0], [0.0, np.inf], [1.0, 2.0, 3.0], "x", np.array([np.nan, 0.0]),
                np.array([0.0, -np.inf], dtype=np.float32), np.array([np.inf, np.inf]), np.zeros(3)):
        with pytest.raises(ValueError, match="action must"):
            shielded.step(bad)
        np.testing.assert_array_equal(shielded.unwrapped.full_state, s)
    assert (shielded._n_steps, shielded._n_interventions) == n0
    _, _, _, _, info = shielded.step(np.array([5.0, -7.0]))             # out of the box: clipped, as the env does
    if not info["shield"]["intervened"]:
        assert info["shield"]["applied_normalized"].tolist() == [1.0, -1.0]
    with pytest.raises(ValueError, match="shield"):
        make_env(map="paper", shield="yes")
    with pytest.raises(ValueError, match="certificate"):
        make_env(map="paper", certificate=paper_cert)
    with pytest.raises(ValueError, match="horizon"):
        make_env(map="paper", shield={"horizon": -1.0}, certificate=paper_cert)
    with pytest.raises(ValueError, match="unknown key"):
        make_env(map="paper", shield={"horizont": 3.0}, certificate=paper_cert)
    with pytest.raises(ValueError, match="removed in certificate format 2"):      # issue #12 §4
        make_env(map="paper", shield={"tracking_tolerance": 50, "tracking_rate_tolerance": 50},
                 certificate=paper_cert)
    with pytest.raises(ValueError, match="vectorization_mode='sync'"):
        gym.make_vec("TankTrailer-v0", num_envs=2, shield=True)
    with pytest.raises(ValueError, match="not a safe start"):
        # trailer heading against the field and a jackknifed hitch: the backup cannot save it
        shielded.reset(options={"state": [8.0, 0.0, 0.0, 1.2, 3.0, 0.0]})


def test_certificate_for_another_map_is_rejected(paper_cert):
    with pytest.raises(CertificateError, match="not for the env's map 'harbor'") as exc:
        FollowSetShield(TankTrailerEnv(map="harbor"), certificate=paper_cert)
    assert exc.value.code == 3


def test_certificate_file_is_checked(paper_cert, tmp_path):
    path = paper_cert.save(tmp_path / "paper.cert")
    env = FollowSetShield(TankTrailerEnv(map="paper"), certificate=path, config=UNPROVED)
    assert env.certificate.map_hash == paper_cert.map_hash
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "bad.cert").write_bytes(bytes(raw))
    with pytest.raises(CertificateError):
        FollowSetShield(TankTrailerEnv(map="paper"), certificate=tmp_path / "bad.cert", config=UNPROVED)


def test_sync_vector_env_is_shielded(paper_cert, monkeypatch):
    venv = gym.make_vec("TankTrailer-v0", num_envs=2, vectorization_mode="sync", shield=UNPROVED,
                        certificate=paper_cert)
    venv.reset(seed=0)
    _, _, _, _, info = venv.step(venv.action_space.sample())
    assert "shield" in info and info["shield"]["intervened"].shape == (2,)


def test_render_shows_follow_set_v_and_interventions(paper_cert):
    env = FollowSetShield(TankTrailerEnv(map="paper", render_mode="rgb_array"), certificate=paper_cert,
                          config=UNPROVED)
    env.reset(seed=0)
    plain = TankTrailerEnv(map="paper", render_mode="rgb_array")
    plain.reset(seed=0)
    f0, p0 = env.render(), plain.render()
    assert f0.shape == p0.shape
    # the overlays tint the free space: the shielded frame differs from the plain one away from the robot
    assert np.mean(np.any(f0 != p0, axis=-1)) > 0.2
    adv = AdversarialPolicy("paper", seed=0)
    for _ in range(300):
        _, _, term, trunc, info = env.step(adv(env))
        if info["shield"]["intervened"]:
            break
    assert info["shield"]["intervened"]
    frame = env.render()
    red = (frame[..., 0] > 200) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
    assert red[0].mean() > 0.9 and red.sum() > 1000        # red border and the cross of the intervention


def test_velocity_mode_is_shielded_too(paper_cert):
    """action_mode='velocity': the shield simulates the env's own tracking-controller input, so an
    accepted step lands where it simulated and the attack never violates."""
    env = FollowSetShield(TankTrailerEnv(map="paper", action_mode="velocity"), certificate=paper_cert,
                          config=UNPROVED)
    base = env.unwrapped
    adv = AdversarialPolicy("paper", seed=3)
    interventions = 0
    for ep in range(2):
        env.reset(seed=ep)
        adv.reset(ep)
        for _ in range(300):
            s = base.full_state
            _, _, term, _, info = env.step(adv(env))
            assert info["cost"] == 0
            ref, _ = model.advance(s, info["shield"]["applied_action"], base.hitch, base.sim.dt, base.sim.substeps,
                                   base.sim.min_speed, base.sim.stall_accel, wrap=True)
            np.testing.assert_array_equal(base.full_state, ref)
            interventions += info["shield"]["intervened"]
            if term:
                break
    assert interventions > 0


def test_a_shielded_env_can_be_deepcopied_and_pickled(shielded):
    """gymnasium tools and some vector-env setups copy envs: a copy (and a pickle round trip) of a
    shielded env after reset takes the same decisions on the same actions as the original."""
    import copy
    import pickle
    shielded.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        shielded.step(rng.uniform(-1, 1, 2))
    twins = [copy.deepcopy(shielded), pickle.loads(pickle.dumps(shielded))]
    actions = rng.uniform(-1, 1, (40, 2))
    ref = [shielded.step(a) for a in actions]
    for twin in twins:
        out = [twin.step(a) for a in actions]
        assert np.array_equal(np.array([o[0] for o in out]), np.array([r[0] for r in ref]))
        assert [o[4]["shield"]["intervened"] for o in out] == [r[4]["shield"]["intervened"] for r in ref]


def test_where_the_base_field_vanishes_the_rollout_reports_it_instead_of_raising(shielded):
    """paper's backup is Ψ_v = v·Ψ/|Ψ| of a Van der Pol field whose base Ψ is exactly 0 at y = (0, 0): there the
    kernels divide by zero. IEEE division (error_model="numpy") makes it a status, not a ZeroDivisionError out of
    the env's step; the chain rule itself gives NaN there."""
    f = np.zeros(14)
    sk.constant_speed_row(f, 1.0)
    assert not np.isfinite(f).any()
    field = shielded.field
    assert np.array_equal(field.base(np.array([0.0, 0.0])), [0.0, 0.0])          # the premise
    hitch = shielded.unwrapped.hitch
    s = np.array([hitch, 0.0, 0.0, 0.0, 1.0, 0.0])                               # trailer centre y = (0, 0)
    status, k = shielded.verify_backup(s)
    assert status == "singular" and k == 0
    with pytest.raises(ValueError, match=r"not a safe start for the shield.*singular"):
        shielded.reset(seed=0, options={"state": s[:5]})                        # a clear refusal


def test_compiled_entry_computes_what_the_dispatcher_computes():
    """sk.compiled_entry: the kernel compiled for the given argument types, called without numba's per-call
    typing, returns the dispatcher's result on the same arguments (here backup rollouts of paper's backup
    from random states, with the shield's NamedTuple arguments)."""
    env = TankTrailerEnv(map="paper")
    env.reset(seed=0)
    cert = cached_certificate(load_map("paper"))
    sh = FollowSetShield(env, certificate=cert, config=UNPROVED)
    m = sh.members[0]
    rng = np.random.default_rng(5)
    s0 = env.full_state
    out_a, out_b = np.empty(sk.OUT_SIZE), np.empty(sk.OUT_SIZE)
    entry = sk.compiled_entry(sk.shield_check, s0, np.zeros(2), np.zeros(2), True, env.step_params, m.params,
                              m.tape, m.viable_ok, sh.inside_raster, sh.geometry, out_a)
    assert callable(entry)
    statuses = set()
    for _ in range(60):
        s = s0 + np.r_[rng.normal(0, 2.0, 2), rng.normal(0, 0.3, 2), rng.normal(0, 0.3), rng.normal(0, 0.5)]
        act = rng.uniform(-1.5, 1.5, 2)
        a = entry(s.copy(), act, np.zeros(2), True, env.step_params, m.params, m.tape, m.viable_ok,
                  sh.inside_raster, sh.geometry, out_a)
        b = sk.shield_check(s.copy(), act, np.zeros(2), True, env.step_params, m.params, m.tape, m.viable_ok,
                            sh.inside_raster, sh.geometry, out_b)
        assert a == b
        np.testing.assert_array_equal(out_a, out_b)
        statuses.add(a[0])
    assert len(statuses) >= 2          # both accepted and refused decisions were compared

    def plain(x):                      # what NUMBA_DISABLE_JIT=1 makes of a kernel: no compile(), used as is
        return x + 1
    assert sk.compiled_entry(plain, 1.0) is plain


@pytest.mark.parametrize("mode", ["flat", "velocity"])
def test_the_shield_decides_the_same_through_its_compiled_entries_and_numba_dispatch(mode, monkeypatch):
    """FollowSetShield.step calls each member's compiled entry (no typing per call); with the module's kernel
    replaced by a plain Python pass-through it falls back to numba's dispatcher. Both take the same decisions,
    hand-overs and plans, bit for bit, over a family (paper's members) under the adversary."""
    import trailer_env.shield as sh_mod

    def run():
        env = gym.make("TankTrailer-v0", map="paper", shield=True, action_mode=mode, terminate_on_violation=False)
        adv = AdversarialPolicy("paper", seed=1)
        env.reset(seed=1)
        adv.reset(1)
        rec, ep = [], 1
        for _ in range(600):
            _, r, term, trunc, info = env.step(adv(env))
            s = info["shield"]
            rec.append((r, s["intervened"], s["backup"], s["plan_steps"], tuple(s["applied_action"])))
            if term or trunc:
                ep += 1
                env.reset(seed=ep)
                adv.reset(ep)
        return rec

    fast = run()
    real = sk.shield_check
    monkeypatch.setattr(sh_mod.sk, "shield_check", lambda *a: real(*a))
    slow = run()
    assert fast == slow
    assert sum(r[1] for r in fast) >= 5                                     # refusals were compared
    assert sum(a[2] != b[2] for a, b in zip(fast, fast[1:])) >= 1            # and hand-overs
