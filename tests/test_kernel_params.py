"""The kernels' named parameter structures and the public seams the env offers the shield (#11)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from followset import model
from followset.fields import VanDerPol
from followset.mapspec import load_map
from followset.tape import Tape, _eval_points_native, eval_native, native_address, native_tape
from trailer_env import kernels, shield_kernels as sk
from trailer_env.config import ActionLimits, LidarConfig, SimConfig
from trailer_env.env import TankTrailerEnv
from trailer_env.geometry import MapGeometry
from trailer_env.vector import TankTrailerVectorEnv
from trailer_env.world import World


def test_step_params_are_the_configs_by_name():
    lim = ActionLimits(max_jerk=1.5, max_turn_accel=0.7, max_speed=2.5)
    sim = SimConfig(control_period=0.2, substeps=3, min_speed=2e-3, stall_accel=0.5)
    p = kernels.step_params(lim, sim, 1.3, 11.0, 0.9, False)
    assert p.shape == (1,) and p.dtype == kernels.STEP_PARAMS
    r = p[0]
    for name in ("max_jerk", "max_turn_accel", "min_speed", "max_speed", "max_accel", "max_turn_rate",
                 "envelope_gain"):
        assert r[name] == getattr(lim, name), name
    assert (r["hitch"], r["dt"], r["substeps"], r["sim_min_speed"], r["stall_accel"]) == (1.3, sim.dt, 3, 2e-3, 0.5)
    assert (r["lidar_range"], r["hitch_bound"], r["terminate_on_violation"]) == (11.0, 0.9, 0)


def test_single_and_vector_env_build_the_same_step_params():
    kw = dict(map="harbor", sim={"substeps": 2}, limits={"max_jerk": 1.0}, lidar={"max_range": 9.0},
              terminate_on_violation=False)
    single = TankTrailerEnv(**kw)
    vec = TankTrailerVectorEnv(num_envs=2, **kw)
    assert single.step_params.tobytes() == vec._params.tobytes()
    r = single.step_params[0]
    assert r["substeps"] == 2 and r["max_jerk"] == 1.0 and r["lidar_range"] == 9.0
    assert r["hitch_bound"] == single.hitch_bound == load_map("harbor").hitch_bound


def test_single_step_reads_its_params_by_name():
    """Changing one named field changes exactly what it names: lidar_range -> the ray ends' distance."""
    env = TankTrailerEnv(map="paper")
    env.reset(seed=0)
    w = env._world
    for rng_m in (4.0, 15.0):
        p = env.step_params.copy()
        p[0]["lidar_range"] = rng_m
        s, z, obs7 = env.full_state, env.flat_state, np.empty(7)
        ok, *_ = kernels.single_step(s, z, np.array([0.1, -0.2]), np.zeros(2), True, p, np.zeros(2), w.ray_dirs,
                                     w.n_tank_rays, w.points, obs7)
        assert ok
        np.testing.assert_allclose(np.hypot(*(w.points[2] - w.points[0])), rng_m, rtol=1e-12)
        np.testing.assert_allclose(z, model.flat_from_state(s[:5], s[5], env.hitch), atol=1e-12)


def test_shield_params_need_every_field_by_name():
    names = sk.SHIELD_PARAMS.names
    full = {n: 1.0 for n in names}
    sp = sk.shield_params(**full)
    assert sp.shape == (1,) and all(sp[0][n] == 1 for n in names)
    with pytest.raises(ValueError, match="missing field.*'P11'"):
        sk.shield_params(**{n: 1.0 for n in names if n != "P11"})
    with pytest.raises(ValueError, match="unknown field.*'gain'"):
        sk.shield_params(gain=1.0, **full)


@pytest.mark.parametrize("name", ["paper", "islands:3"])
def test_robot_geometry_is_the_map_geometry_with_margins(name):
    geo = MapGeometry(load_map(name))
    g0 = kernels.robot_geometry(geo)
    g = kernels.robot_geometry(geo, collision_margin=0.2, workspace_margin=0.5)
    pts, nrm, start, noff = geo.piece_arrays
    assert g.points is pts and g.normals is nrm and g.starts is start and g.offsets is noff
    assert g0.reach == geo.reach and g.reach == pytest.approx(geo.reach + 0.2)
    np.testing.assert_array_equal(g0.workspace, geo.workspace_box)
    np.testing.assert_allclose(g.workspace, geo.workspace_box + np.array([0.5, -0.5, 0.5, -0.5]))
    assert g.bboxes.shape == (len(start) - 1, 4) and g.footprint.shape == (5,)
    # the collision test through the named structure is MapGeometry's own
    rng = np.random.default_rng(0)
    (x0, x1), (y0, y1) = geo.spec.workspace
    n = 400
    verts = np.concatenate([np.asarray(p) for p in geo.spec.obstacles])
    c = np.where(np.arange(n)[:, None] % 2 == 0, rng.uniform([x0, y0], [x1, y1], (n, 2)),
                 verts[rng.integers(len(verts), size=n)] + rng.normal(size=(n, 2)))    # half near an obstacle
    x = np.column_stack([c, rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), np.ones(n), np.zeros(n)])
    P, Pn = np.empty((10, 2)), np.empty((10, 2))
    sp = sk.shield_params(**{n: 0.0 for n in sk.SHIELD_PARAMS.names} | {"hitch_bound": 10.0,
                                                                           "robot_reach": geo.reach})[0]
    depth = geo.collision_depth(x[:, :5])
    outside = geo.outside_workspace(x[:, :5])
    codes = np.array([sk.violation_code(xi, sp, g0, P, Pn, 0.0, 0.0, 0.0) for xi in x])
    assert np.all((codes == sk.COLLISION) == (depth < 0))
    assert np.all((codes == sk.WORKSPACE) == (outside & (depth >= 0)))
    assert (codes == sk.COLLISION).sum() > 20 and (codes == sk.OK).sum() > 20


def test_lidar_geometry_and_field_tape():
    geo = MapGeometry(load_map("harbor"), LidarConfig(tank_rays=3, trailer_rays=5))
    lg = kernels.lidar_geometry(geo)
    assert lg.n_tank == 3 and lg.dirs.shape == (8, 2) and lg.segments.shape == (len(lg.lengths), 4)
    tape = VanDerPol().tape(("psi", "jacobian", "hessian"))
    ft = sk.field_tape(tape)
    assert ft.code is tape.code and ft.consts is tape.consts and ft.outs is tape.outs
    assert ft.n_regs == tape.n_regs and isinstance(ft.n_regs, int)
    assert ft.fn_address == native_tape(tape).address        # one compiled function per tape structure
    other = VanDerPol(mu=2.0, center=(1.0, -3.0)).tape(("psi", "jacobian", "hessian"))
    if np.array_equal(other.code, tape.code):                # parameters are constants: the same function
        assert native_address(other) == ft.fn_address
    y = np.random.default_rng(0).uniform(-20, 20, (500, 2))
    assert np.array_equal(eval_native(tape, y), tape(y))     # bit for bit eval_tape's


def test_native_tape_refuses_malformed_tapes_and_short_buffers():
    tape = VanDerPol().tape(("psi",))
    bad_reg = Tape(np.array([[3, 2, 0, 7]]), np.zeros(0), np.array([2]), 3)       # reads register 7: never written
    bad_const = Tape(np.array([[0, 2, 1, 0]]), np.zeros(1), np.array([2]), 3)     # constant 1 of 1
    bad_op = Tape(np.array([[42, 2, 0, 1]]), np.zeros(0), np.array([2]), 3)
    bad_out = Tape(np.array([[1, 2, 0, 1]]), np.zeros(0), np.array([5]), 3)       # output register 5 unwritten
    for t, match in ((bad_reg, "unwritten register"), (bad_const, "constant beyond"), (bad_op, "unknown opcode"),
                     (bad_out, "output 0 reads register 5")):
        with pytest.raises(ValueError, match=match):
            native_tape(t)
    with pytest.raises(ValueError, match="constant beyond"):
        native_tape(Tape(tape.code, tape.consts[:-1], tape.outs, tape.n_regs))    # fewer constants than it reads
    # the compiled function checks the buffer sizes it is given (0: nothing read or written)
    fn, y, out = native_address(tape), np.zeros((1, 2)), np.full((1, len(tape.outs)), 7.0)
    assert len(tape.consts) > 0
    assert not _eval_points_native(fn, tape.consts[:-1].copy(), y, out) and np.all(out == 7.0)
    assert not _eval_points_native(fn, tape.consts, y, np.full((1, len(tape.outs) - 1), 7.0))
    assert _eval_points_native(fn, tape.consts, y, out) and np.array_equal(out, tape(y))


def test_a_field_tape_pickles_as_its_tape_and_takes_the_address_of_its_process():
    """FieldTape carries a machine address, valid only in its process: a pickle holds the tape, and loading it
    looks the compiled function up (or compiles it) where it is loaded."""
    import pickle
    import subprocess
    import sys
    tape = VanDerPol().tape(("psi", "jacobian", "hessian"))
    ft = sk.field_tape(tape, speed=1.0)
    blob = pickle.dumps(ft)
    assert str(ft.fn_address).encode() not in blob
    again = pickle.loads(blob)
    assert again.fn_address == ft.fn_address and again.speed == 1.0 and np.array_equal(again.consts, ft.consts)
    code = ("import pickle, sys, numpy as np; from followset.tape import eval_native, Tape; "
            "ft = pickle.loads(sys.stdin.buffer.read()); t = Tape(ft.code, ft.consts, ft.outs, ft.n_regs); "
            "print(ft.fn_address == __import__('followset.tape', fromlist=['x']).native_address(t), "
            "np.array_equal(eval_native(t, np.array([[1.0, 2.0]])), t(np.array([[1.0, 2.0]]))))")
    res = subprocess.run([sys.executable, "-c", code], input=blob, capture_output=True, timeout=300)
    assert res.returncode == 0, res.stderr.decode()[-2000:]
    assert res.stdout.split() == [b"True", b"True"]


def test_a_field_tape_without_its_compiled_function_gives_nan_and_singular():
    """A FieldTape not made by field_tape has fn_address 0: the kernels must report singular and leave NaN,
    never stale values, in the backup input they return."""
    from trailer_env.shield import FollowSetShield
    env = FollowSetShield(TankTrailerEnv(map="paper"))
    env.reset(seed=2)
    m = env.members[0]
    p, sp_, tape, vok = env.unwrapped.step_params, m.params, m.tape, m.viable_ok
    geom = kernels.robot_geometry(MapGeometry(load_map("paper")), collision_margin=sk.MAX_MOTION_MARGIN,
                                  workspace_margin=0.0)                  # the shield's broad phase
    s0 = env.unwrapped.full_state
    assert sk.STATUS[sk.backup_rollout(s0.copy(), p, sp_, tape, vok, geom)[0]] == "verified"   # the premise
    bare = sk.FieldTape(tape.code, tape.consts, tape.outs, tape.n_regs, tape.speed)    # no compiled function
    assert sk.STATUS[sk.backup_rollout(s0.copy(), p, sp_, bare, vok, geom)[0]] == "singular"
    out = np.zeros(sk.OUT_SIZE)
    assert sk.STATUS[sk.shield_check(s0, np.zeros(2), np.zeros(2), True, p, sp_, bare, vok, env.inside_raster, geom,
                                     out)[0]] == "singular"
    assert np.isnan(out[2:8]).all()                           # the backup input is NaN, never a stale value
    np.testing.assert_array_equal(out[8:10], [0.0, 0.0])        # the agent's normalized action (clipped)
    with pytest.raises(ValueError, match="parameter 'out' must hold at least OUT_SIZE"):
        sk.shield_check(s0, np.zeros(2), np.zeros(2), True, p, sp_, tape, vok, env.inside_raster, geom, np.zeros(8))


def test_env_accessors_for_the_shield():
    env = TankTrailerEnv(map="paper")
    assert not env.has_state
    with pytest.raises(Exception, match="reset"):
        env.flat_state
    env.reset(seed=4)
    assert env.has_state and env.flat_mode
    np.testing.assert_allclose(env.flat_state[:2], env.trailer_position, atol=1e-12)
    assert env.hitch_bound == pytest.approx(math.radians(load_map("paper").hitch_bound_deg))
    z = env.flat_state
    z[:] = 0.0                                               # a copy: the env is unchanged
    assert np.any(env.flat_state != 0.0)
    # the no-copy accessors: the env's own arrays, updated in place by step, replaced by reset
    s_arr, z_arr = env.state_array, env.flat_array
    np.testing.assert_array_equal(s_arr, env.full_state)
    np.testing.assert_array_equal(z_arr, env.flat_state)
    env.step(np.array([0.3, -0.2]))
    assert env.state_array is s_arr and env.flat_array is z_arr
    np.testing.assert_array_equal(s_arr, env.full_state)
    np.testing.assert_array_equal(z_arr, env.flat_state)
    env.reset(seed=5)
    assert env.state_array is not s_arr
    env.set_flat_override(np.array([0.25, -0.5]))
    with pytest.raises(ValueError, match="set_flat_override: parameter 'a'"):
        env.set_flat_override(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="set_flat_override: parameter 'a'"):
        env.set_flat_override(np.zeros(3))


@pytest.mark.parametrize("name", ["harbor", "islands:4"])
def test_world_public_api_equals_fast_path(name):
    """World(fast=False), every query through pymunk's public API, answers as the fast path."""
    spec = load_map(name)
    lid = LidarConfig(tank_rays=4, trailer_rays=6, max_range=10.0)
    fast, public = World(spec, lid), World(spec, lid, fast=False)
    assert fast.fast and not public.fast
    rng = np.random.default_rng(7)
    (x0, x1), (y0, y1) = spec.workspace
    n_coll = n_out = 0
    for _ in range(200):
        x = np.array([rng.uniform(x0 - 1, x1 + 1), rng.uniform(y0 - 1, y1 + 1), rng.uniform(-4, 4),
                      rng.uniform(-4, 4), 1.0])
        fast.set_state(x)
        public.set_state(x)
        np.testing.assert_array_equal(fast.lidar_ranges(), public.lidar_ranges())
        assert fast.collides() == public.collides()
        assert fast.outside_workspace() == public.outside_workspace()
        n_coll += public.collides()
        n_out += public.outside_workspace()
    assert 0 < n_coll < 200 and 0 < n_out < 200
