"""The actuator envelope (issue #12, docs/design/shield_proof.md §2): Envelope / Backup, the steady inputs of
the backup, ConstantSpeed fields and the ActuatorEnvelope constraint.

Every interval claim is checked against an independent float computation on dense samples: steady_inputs
against nested finite differences of float RK4 trajectories, the constraint's INSIDE / OUTSIDE verdicts
against steady_inputs at samples of each box, ConstantSpeed's enclosures against its float values and finite
differences.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from followset import interval as ia
from followset.constraints import ActuatorEnvelope, Verdict, constraint_from_dict
from followset.enclosure import enclose
from followset.envelope import (Backup, Envelope, EnvelopeError, check_speed, pick_speed, row_margins,
                                steady_inputs)
from followset.fields import ConstantSpeed, Loiter, VanDerPol, field_from_dict
from followset.mapspec import load_map
from followset.robot import TankTrailer
from followset.sivia import follow_set

PAPER = load_map("paper").field                       # Van der Pol, mu 1, scale 0.1, speed 0.05
LOITER = Loiter(center=(2.0, -1.0), radius=8.0, speed=1.5, gain=1.0)
FIELDS = {"paper": PAPER, "loiter": LOITER}
POINTS = {"paper": [(5.0, 10.0), (-15.0, 3.0), (12.0, -12.0), (20.0, 0.0), (-3.0, -18.0)],
          "loiter": [(5.0, 3.0), (12.0, -2.0), (-4.0, -9.0), (2.0, 6.5)]}


# ------------------------------------------------------------------------------------ Envelope / Backup
def test_envelope_defaults_equal_action_limits():
    from trailer_env.config import ActionLimits
    L, E = ActionLimits(), Envelope()
    for f in dataclasses.fields(Envelope):
        assert getattr(E, f.name) == getattr(L, f.name), f.name


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(Envelope)])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "1.0", None])
def test_envelope_refuses_bad_values_naming_the_field(name, bad):
    with pytest.raises(ValueError, match=f"'{name}'"):
        Envelope(**{name: bad})


def test_envelope_speed_order_and_dicts():
    with pytest.raises(ValueError, match="min_speed.*max_speed"):
        Envelope(min_speed=3.0, max_speed=3.0)
    e = Envelope(max_jerk=3.5, tracking_k0=0.25)
    assert Envelope.from_dict(e.to_dict()) == e
    assert Envelope.from_dict({}) == Envelope()
    assert Envelope.from_dict({"max_speed": 4}).max_speed == 4.0
    with pytest.raises(ValueError, match="max_sped"):
        Envelope.from_dict({"max_sped": 4.0})
    with pytest.raises(ValueError, match="expected an object"):
        Envelope.from_dict([1, 2])


def test_backup_validation_and_dicts():
    assert Backup().speed == "auto" and Backup().reserve == 0.25
    assert Backup().error_radius == 0.1 and Backup().control_period == 0.1
    b = Backup(speed=1.5, reserve=0.0, error_radius=0.05, control_period=0.2)
    assert Backup.from_dict(b.to_dict()) == b
    assert Backup.from_dict({"speed": "auto"}) == Backup()
    for kw, name in [({"speed": "fast"}, "speed"), ({"speed": 0.0}, "speed"), ({"speed": True}, "speed"),
                     ({"speed": float("nan")}, "speed"), ({"reserve": 1.0}, "reserve"),
                     ({"reserve": -0.1}, "reserve"), ({"reserve": float("nan")}, "reserve"),
                     ({"reserve": False}, "reserve"), ({"error_radius": 0.0}, "error_radius"),
                     ({"error_radius": "0.1"}, "error_radius"), ({"control_period": -0.1}, "control_period"),
                     ({"control_period": float("inf")}, "control_period")]:
        with pytest.raises(ValueError, match=f"'{name}'"):
            Backup(**kw)
    with pytest.raises(ValueError, match="gains"):
        Backup.from_dict({"gains": [2, 1]})


# ------------------------------------------------------------------------------------ steady inputs
def _rk4_samples(f, y0, h, n_sub=8, reach=4):
    """y(t0 + j·h), j = -reach..reach, of ẏ = f(y) by float RK4 (step h/n_sub) from y(t0) = y0."""
    def step(y, dt):
        k1 = f(y)
        k2 = f(y + 0.5 * dt * k1)
        k3 = f(y + 0.5 * dt * k2)
        k4 = f(y + dt * k3)
        return y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out = {0: np.asarray(y0, float)}
    for sign in (1, -1):
        y = out[0]
        for j in range(1, reach + 1):
            for _ in range(n_sub):
                y = step(y, sign * h / n_sub)
            out[sign * j] = y
    return np.array([out[j] for j in range(-reach, reach + 1)])


def _d5(values, h):
    """5-point central difference at the middle of each window of 5 consecutive samples."""
    v = np.asarray(values)
    return (v[:-4] - 8 * v[1:-3] + 8 * v[3:-1] - v[4:]) / (12 * h)


def _numeric_inputs(f, y0, h):
    """z3, z4, z6, a1, a2 at y0 by nested 5-point differences along the float trajectory of ẏ = f(y):
    z3 = |ẏ|, z5 = heading of ẏ (unwrapped), z4 = ż3, z6 = ż5, a1 = ż4, a2 = ż6 (ẏ from f at the samples:
    the trajectory's own velocity, not the formulas under test)."""
    ys = _rk4_samples(f, y0, h)
    vel = np.array([f(y) for y in ys])
    z3 = np.hypot(vel[:, 0], vel[:, 1])
    z5 = np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))
    z4, z6 = _d5(z3, h), _d5(z5, h)            # at j = -2..2
    return {"z3": z3[4], "z4": z4[2], "z6": z6[2], "a1": _d5(z4, h)[0], "a2": _d5(z6, h)[0]}


def _unit_speed(f, v):
    """Ψ_v = v·Ψ/|Ψ| in plain numpy (independent of ConstantSpeed's symbolic code)."""
    def g(y):
        p = f(y)
        return v * p / np.hypot(p[..., 0], p[..., 1])[..., None]
    return g


@pytest.mark.parametrize("name", ["paper", "loiter"])
@pytest.mark.parametrize("speed", [None, 1.5])
def test_steady_inputs_match_finite_differences_of_trajectories(name, speed):
    f = FIELDS[name]
    traj = f if speed is None else _unit_speed(f, speed)
    h = 0.05 if (name == "paper" and speed is None) else 0.02     # [s] stencil step (paper: slow field)
    worst = 0.0
    for y0 in POINTS[name]:
        ref = _numeric_inputs(traj, np.array(y0), h)
        q = steady_inputs(f, np.array(y0), speed=speed)
        for k, r in ref.items():
            err = abs(float(q[k]) - r)
            worst = max(worst, err / (1.0 + abs(r)))
            assert err <= 2e-6 * (1.0 + abs(r)), (name, speed, y0, k, float(q[k]), r)
        if speed is not None:   # curvature and its arc-length derivative: z6 / v and a2 / v²
            assert abs(q["kappa"] * speed - ref["z6"]) <= 2e-6
            assert abs(q["dkds"] * speed**2 - ref["a2"]) <= 2e-6
    assert worst < 2e-6


def test_steady_inputs_batched_and_constant_speed_consistent():
    y = np.array([[5.0, 10.0], [12.0, -12.0], [-15.0, 3.0]])
    q = steady_inputs(PAPER, y)
    qv = steady_inputs(PAPER, y, speed=2.0)
    assert q["z3"].shape == (3,) and qv["a2"].shape == (3,)
    # same streamlines: κ and dκ/ds do not depend on the speed; z6 = z3·κ for the field as is
    np.testing.assert_allclose(q["kappa"], qv["kappa"], rtol=1e-12)
    np.testing.assert_allclose(q["z6"], q["z3"] * q["kappa"], rtol=1e-12)
    np.testing.assert_allclose(qv["z6"], 2.0 * qv["kappa"], rtol=1e-12)
    # the steady inputs of Ψ_v equal those of the ConstantSpeed field as is
    qc = steady_inputs(ConstantSpeed(PAPER, 2.0), y)
    for k in ("z3", "z4", "z6", "a1", "a2", "kappa", "dkds"):
        np.testing.assert_allclose(qc[k], qv[k], rtol=1e-9, atol=1e-11)
    with pytest.raises(ValueError, match="'speed'"):
        steady_inputs(PAPER, y, speed=-1.0)
    with pytest.raises(ValueError, match="'y'"):
        steady_inputs(PAPER, np.zeros((3, 3)))


# ------------------------------------------------------------------------------------ ConstantSpeed
CS = {"paper": ConstantSpeed(PAPER, 1.5), "loiter": ConstantSpeed(LOITER, 2.0)}


def _sample_points(name, n, rng):
    if name == "paper":
        y = rng.uniform(-25, 25, size=(4 * n, 2))
    else:
        y = np.array(LOITER.center) + rng.uniform(-15, 15, size=(4 * n, 2))
    P = FIELDS[name](y)
    return y[np.hypot(P[:, 0], P[:, 1]) > 0.05][:n]


@pytest.mark.parametrize("name", ["paper", "loiter"])
def test_constant_speed_float_quantities(name):
    f, base = CS[name], FIELDS[name]
    rng = np.random.default_rng(1)
    y = _sample_points(name, 50, rng)
    P, Pb = f(y), base(y)
    np.testing.assert_allclose(np.hypot(P[:, 0], P[:, 1]), f.speed, rtol=1e-12)           # |Ψ_v| = v
    det = P[:, 0] * Pb[:, 1] - P[:, 1] * Pb[:, 0]
    assert np.all(np.abs(det) <= 1e-12 * np.hypot(Pb[:, 0], Pb[:, 1]) * f.speed)             # Ψ_v ∥ Ψ
    assert np.all((P * Pb).sum(1) > 0)                                                      # same direction
    np.testing.assert_allclose(P, _unit_speed(base, f.speed)(y), rtol=1e-12, atol=1e-14)
    # derivatives against central differences of the next lower one
    d = 1e-5
    J, H = f.jacobian(y), f.hessian(y)
    for j in range(2):
        e = np.zeros(2)
        e[j] = d
        np.testing.assert_allclose((f(y + e) - f(y - e)) / (2 * d), J[:, :, j], atol=1e-7)
        np.testing.assert_allclose((f.jacobian(y + e) - f.jacobian(y - e)) / (2 * d), H[:, :, :, j], atol=1e-7)
    np.testing.assert_allclose(f.lie2(y), np.einsum("nij,nj->ni", J, P), atol=1e-12)
    # L³Ψ = J(L²Ψ)·Ψ with J(L²Ψ) by central differences
    JL2 = np.stack([(f.lie2(y + [d, 0]) - f.lie2(y - [d, 0])) / (2 * d),
                    (f.lie2(y + [0, d]) - f.lie2(y - [0, d])) / (2 * d)], axis=-1)
    np.testing.assert_allclose(f.lie3(y), np.einsum("nij,nj->ni", JL2, P), atol=1e-7)


def _d3psi_float(f, y):
    return f.d3psi(y)


@pytest.mark.parametrize("name", ["paper", "loiter"])
def test_constant_speed_d3psi_against_finite_differences(name):
    f = CS[name]
    y = _sample_points(name, 20, np.random.default_rng(2))
    D3 = _d3psi_float(f, y)
    d = 1e-4
    for l in range(2):
        e = np.zeros(2)
        e[l] = d
        fd = (f.hessian(y + e) - f.hessian(y - e)) / (2 * d)
        np.testing.assert_allclose(D3[..., l], fd, atol=2e-6, rtol=1e-5)


_ENCLOSURE_CASES = ([(n, q) for n in ("paper", "loiter")
                     for q in ("psi", "jacobian", "hessian", "d3psi", "lie2", "lie3")]
                    + [(n + "-base", "flat_terms") for n in ("paper", "loiter")])


@pytest.mark.parametrize("name, quantity", _ENCLOSURE_CASES)
def test_constant_speed_interval_enclosures_contain_samples(name, quantity):
    """Natural and mean-value ∩ natural enclosures hold float samples (corners, centre, random points) of
    random boxes: for Ψ_v and, for flat_terms (what ActuatorEnvelope evaluates), for the base fields. (The
    mean-value form of d3psi needs 4th derivatives of Ψ_v: ~10 s of sympy to compile them before they came by
    forward mode, < 1 s now.)"""
    name = name.replace("-base", "")
    f = CS[name] if quantity != "flat_terms" else FIELDS[name]
    rng = np.random.default_rng(3)
    c = _sample_points(name, 40, rng)
    w = rng.uniform(0.01, 0.3, size=c.shape)
    Y1, Y2 = ia.Interval(c[:, 0] - w[:, 0], c[:, 0] + w[:, 0]), ia.Interval(c[:, 1] - w[:, 1], c[:, 1] + w[:, 1])
    nat = f.interval(quantity, Y1, Y2)
    cen = f.interval_centered(quantity, Y1, Y2)
    u = rng.uniform(-1, 1, size=(9,) + c.shape)
    u[0] = 0.0
    u[1:5] = np.array([[[sx, sy]] for sx in (-1, 1) for sy in (-1, 1)])      # corners
    for k in range(len(u)):
        y = c + u[k] * w
        if quantity == "d3psi":
            vals = _d3psi_float(f, y).reshape(len(y), -1)
        elif quantity == "flat_terms":
            P, L2, L3 = f(y), f.lie2(y), f.lie3(y)
            vals = np.stack([(P * P).sum(1), (P * L2).sum(1), P[:, 0] * L2[:, 1] - P[:, 1] * L2[:, 0],
                             (P * L3).sum(1), P[:, 0] * L3[:, 1] - P[:, 1] * L3[:, 0]], axis=1)
        else:
            vals = getattr(f, quantity)(y).reshape(len(y), -1)
        for i, (a, b) in enumerate(zip(nat, cen)):
            tol = 1e-9 * (1 + np.abs(vals[:, i]))          # float rounding of the reference only
            assert np.all(a.lo <= vals[:, i] + tol) and np.all(vals[:, i] - tol <= a.hi), (quantity, i)
            assert np.all(b.lo <= vals[:, i] + tol) and np.all(vals[:, i] - tol <= b.hi), (quantity, i)


@pytest.mark.parametrize("name", ["paper", "loiter"])
def test_constant_speed_d3psi_natural_enclosure(name):
    f = CS[name]
    rng = np.random.default_rng(8)
    c = _sample_points(name, 40, rng)
    w = rng.uniform(0.01, 0.3, size=c.shape)
    out = f.interval("d3psi", ia.Interval(c[:, 0] - w[:, 0], c[:, 0] + w[:, 0]),
                     ia.Interval(c[:, 1] - w[:, 1], c[:, 1] + w[:, 1]))
    for _ in range(8):
        vals = f.d3psi(c + rng.uniform(-1, 1, size=c.shape) * w).reshape(len(c), -1)
        for i, a in enumerate(out):
            tol = 1e-9 * (1 + np.abs(vals[:, i]))
            assert np.all(a.lo <= vals[:, i] + tol) and np.all(vals[:, i] - tol <= a.hi), i


@pytest.mark.parametrize("name", ["paper", "loiter"])
def test_constant_speed_tape_matches_float(name):
    f = CS[name]
    y = _sample_points(name, 30, np.random.default_rng(4))
    t = f.tape(("psi", "jacobian", "hessian"))(y)
    ref = np.concatenate([f(y), f.jacobian(y).reshape(len(y), 4), f.hessian(y).reshape(len(y), 8)], axis=1)
    np.testing.assert_allclose(t, ref, rtol=1e-12, atol=1e-13)


def test_constant_speed_cycle_and_period():
    f = CS["loiter"]
    assert f.period == pytest.approx(2 * math.pi * LOITER.radius / f.speed, rel=1e-15)
    np.testing.assert_array_equal(f.cycle_point(), LOITER.cycle_point())
    pts = f.limit_cycle(1.0)
    r = np.hypot(*(pts - np.array(LOITER.center)).T)
    assert np.max(np.abs(r - LOITER.radius)) < 1e-6
    assert np.hypot(*(pts[-1] - pts[0])) < 0.1                  # one period closes the circle
    g = CS["paper"]
    n = 4000                                                     # fine chord sum over exactly one base period
    base_pts = PAPER.limit_cycle(1.0, dt=PAPER.period / n)[: n + 1]
    length = np.sum(np.hypot(*np.diff(base_pts, axis=0).T))
    assert g.period * g.speed == pytest.approx(length, rel=1e-4)
    pts = g.limit_cycle(1.0)
    step = np.hypot(*np.diff(pts, axis=0).T)
    np.testing.assert_allclose(step, g.speed * g.period / 400, rtol=1e-3)    # |Ψ_v| = v along the points
    # the points lie on the base's cycle (same streamline)
    a, b = base_pts[:-1], base_pts[1:]                              # distance to the base's polyline
    t = np.clip(np.einsum("pkd,kd->pk", pts[:, None, :] - a[None], b - a) / np.sum((b - a) ** 2, 1), 0, 1)
    dist = np.min(np.hypot(*(pts[:, None, :] - (a[None] + t[..., None] * (b - a)[None])).transpose(2, 0, 1)), 1)
    assert np.max(dist) < 0.05
    assert np.hypot(*(pts[-1] - pts[0])) < 0.1


def test_constant_speed_dicts_and_errors():
    for f in CS.values():
        d = f.to_dict()
        assert d["type"] == "ConstantSpeed" and set(d) == {"type", "speed", "base"}
        g = field_from_dict(d)
        assert g == f and g.structure_key == f.structure_key
    assert ConstantSpeed(VanDerPol(), 1.0).structure_key != ConstantSpeed(LOITER, 1.0).structure_key
    for bad in (0.0, -1.0, float("nan"), float("inf"), True, "1.5", None):
        with pytest.raises(ValueError, match="'speed'"):
            ConstantSpeed(LOITER, bad)
    with pytest.raises(ValueError, match="nesting"):
        ConstantSpeed(CS["loiter"], 1.0)
    with pytest.raises(ValueError, match="'base'"):
        ConstantSpeed({"type": "Loiter"}, 1.0)
    d = CS["loiter"].to_dict()
    with pytest.raises(ValueError, match="nesting"):
        field_from_dict({"type": "ConstantSpeed", "speed": 1.0, "base": d})
    with pytest.raises(ValueError, match="extra"):
        field_from_dict({**d, "extra": 1})
    with pytest.raises(ValueError, match="'base'"):
        field_from_dict({"type": "ConstantSpeed", "speed": 1.0})
    with pytest.raises(ValueError, match="'speed'"):
        field_from_dict({"type": "ConstantSpeed", "speed": True, "base": d["base"]})


# ------------------------------------------------------------------------------------ the constraint
def _boxes_enclosure(field, boxes):
    y1 = ia.Interval(boxes[:, 0, 0].copy(), boxes[:, 0, 1].copy())
    y2 = ia.Interval(boxes[:, 1, 0].copy(), boxes[:, 1, 1].copy())
    return enclose(field, TankTrailer(), y1, y2)


def _samples(boxes, n, rng):
    """(B, n, 2): the 4 corners, the centre and n − 5 uniform points of each box."""
    lo, hi = boxes[:, :, 0], boxes[:, :, 1]
    u = rng.uniform(size=(len(boxes), n, 2))
    u[:, :4] = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    u[:, 4] = 0.5
    return lo[:, None, :] + u * (hi - lo)[:, None, :]


def _check_against_samples(con, field, boxes, rng, n=16):
    """Rows proved INSIDE hold at every sample, rows proved OUTSIDE fail at every sample, the quantities'
    enclosures hold the float values, and the box verdicts follow from the rows. Returns the verdict counts."""
    enc = _boxes_enclosure(field, boxes)
    verdict = con.verdict(enc)
    rv = con.row_verdicts(enc)
    q_int = con.quantities(enc)
    ys = _samples(boxes, n, rng)
    base = field.base if isinstance(field, ConstantSpeed) else field
    speed = con.speed if con.speed is not None else getattr(field, "speed", None) \
        if isinstance(field, ConstantSpeed) else con.speed
    q = steady_inputs(base, ys.reshape(-1, 2), speed=speed)
    q = {k: v.reshape(ys.shape[:2]) for k, v in q.items()}
    m = row_margins(q, con.envelope, con.reserve, con.error_radius)
    defined = q_int["n2"].lo > 0
    for k in ("z3", "z4", "z6", "a1", "a2", "kappa", "dkds"):
        iv = q_int[k]
        val = q[k]
        tol = 1e-9 * (1 + np.abs(val))
        ok = (iv.lo[:, None] <= val + tol) & (val - tol <= iv.hi[:, None])
        assert np.all(ok[defined]), k
    slack = 1e-9
    for name, v in rv.items():
        ins, out = v == Verdict.INSIDE, v == Verdict.OUTSIDE
        assert np.all(m[name][ins] <= slack), (name, np.max(m[name][ins], initial=-np.inf))
        mo = m[name][out]
        assert np.all(mo[np.isfinite(mo)] >= -slack), name
    every = np.stack([m[k] for k in rv], axis=0)                       # (rows, B, n)
    ins = verdict == Verdict.INSIDE
    assert np.all(np.max(every[:, ins], axis=0) <= slack)
    outs = verdict == Verdict.OUTSIDE
    viol = np.max(np.where(np.isnan(every), np.inf, every), axis=0)   # NaN: undefined (Ψ = 0): violated
    assert np.all(viol[outs] >= -slack)
    return {k: int(np.sum(verdict == k)) for k in (Verdict.INSIDE, Verdict.UNDECIDED, Verdict.OUTSIDE)}


def _grid_boxes(lo, hi, n):
    xs = np.linspace(lo[0], hi[0], n + 1)
    ys = np.linspace(lo[1], hi[1], n + 1)
    X0, Y0 = np.meshgrid(xs[:-1], ys[:-1], indexing="ij")
    X1, Y1 = np.meshgrid(xs[1:], ys[1:], indexing="ij")
    return np.stack([np.stack([X0.ravel(), X1.ravel()], 1), np.stack([Y0.ravel(), Y1.ravel()], 1)], 1)


@pytest.mark.parametrize("speed", [None, 1.0, 2.0])
@pytest.mark.parametrize("name", ["paper", "loiter"])
def test_actuator_envelope_sound_on_a_grid_of_boxes(name, speed):
    field = FIELDS[name]
    c = np.array([0.0, 0.0]) if name == "paper" else np.array(LOITER.center)
    boxes = np.concatenate([_grid_boxes(c - 28, c + 28, 40), _grid_boxes(c - 6, c + 6, 30)])   # 1.4 m, 0.4 m
    env = Envelope() if name == "loiter" or speed is not None else Envelope(min_speed=0.05, max_speed=1.6)
    con = ActuatorEnvelope(env, speed, 0.25, 0.1 if speed else 0.0)
    counts = _check_against_samples(con, field, boxes, np.random.default_rng(5))
    assert counts[Verdict.INSIDE] > 0.2 * len(boxes)          # the test sees proofs, not only UNDECIDED
    assert counts[Verdict.OUTSIDE] + counts[Verdict.UNDECIDED] > 0


def test_actuator_envelope_sound_on_a_sivia_paving():
    rng = np.random.default_rng(6)
    con = ActuatorEnvelope(Envelope(), 2.0, 0.25, 0.1)
    pav = follow_set(PAPER, TankTrailer(), [con], box=((-30, 30), (-30, 30)), eps=0.4, progress=False)
    assert len(pav.inside) > 1000 and len(pav.outside) > 0
    for boxes, want in ((pav.inside, Verdict.INSIDE), (pav.outside, Verdict.OUTSIDE)):
        pick = boxes[rng.choice(len(boxes), min(len(boxes), 1500), replace=False)]
        enc = _boxes_enclosure(PAPER, pick)
        assert np.all(con.verdict(enc) == want)            # SIVIA's verdicts are the constraint's
        _check_against_samples(con, PAPER, pick, rng, n=12)
    # ConstantSpeed as the enclosure's field: the same verdicts (its base is used)
    pick = pav.outside[:200]
    enc_b, enc_c = _boxes_enclosure(PAPER, pick), _boxes_enclosure(ConstantSpeed(PAPER, 2.0), pick)
    np.testing.assert_array_equal(con.verdict(enc_b), con.verdict(enc_c))
    np.testing.assert_array_equal(ActuatorEnvelope(Envelope(), None, 0.25, 0.1).verdict(enc_c),
                                  con.verdict(enc_b))
    with pytest.raises(ValueError, match="differs"):
        ActuatorEnvelope(Envelope(), 1.0).verdict(enc_c)


def test_actuator_envelope_random_boxes():
    """Random boxes of random sizes anywhere (hypothesis-style, seeded): the sample checks hold."""
    rng = np.random.default_rng(7)
    c = rng.uniform(-25, 25, size=(800, 2))
    w = 10 ** rng.uniform(-3, 0.5, size=(800, 2))
    boxes = np.stack([np.stack([c[:, 0] - w[:, 0], c[:, 0] + w[:, 0]], 1),
                      np.stack([c[:, 1] - w[:, 1], c[:, 1] + w[:, 1]], 1)], 1)
    for speed, reserve in ((None, 0.0), (1.5, 0.25), (3.0, 0.5)):
        env = Envelope(min_speed=0.05, max_speed=1.6, max_turn_rate=0.08, max_turn_accel=0.01)
        _check_against_samples(ActuatorEnvelope(env, speed, reserve), PAPER, boxes, rng, n=10)


def test_actuator_envelope_vanishing_field_is_undecided():
    boxes = np.array([[[-0.1, 0.1], [-0.1, 0.1]], [[-1.0, 0.5], [-0.3, 0.2]]])    # Ψ(0, 0) = 0
    enc = _boxes_enclosure(PAPER, boxes)
    v = ActuatorEnvelope(Envelope(), 1.0).verdict(enc)
    assert np.all(v == Verdict.UNDECIDED)
    # the field as is: the speed there is below min_speed, provably (no division needed): OUTSIDE
    assert np.all(ActuatorEnvelope(Envelope(), None).verdict(enc) == Verdict.OUTSIDE)
    # a speed outside the band: every box OUTSIDE, named by the speed row
    enc2 = _boxes_enclosure(PAPER, np.array([[[5.0, 5.5], [10.0, 10.5]]]))
    con = ActuatorEnvelope(Envelope(), 2.9)
    assert con.verdict(enc2)[0] == Verdict.OUTSIDE
    rows = con.explain(enc2, 0)
    assert rows[0]["row"] == "speed_hi" and rows[0]["verdict"] == "OUTSIDE"
    assert "speed_hi" in con.describe(enc2, 0) and "[[5" in con.describe(enc2, 0)
    assert "all rows proved" in ActuatorEnvelope(Envelope(), 1.0).describe(enc2, 0)
    with pytest.raises(ValueError, match="'i'"):
        con.explain(enc2, 1)


def test_actuator_envelope_dict_and_errors():
    c = ActuatorEnvelope(Envelope(max_jerk=3.0), 1.5, 0.2, 0.05)
    assert constraint_from_dict(c.to_dict()) == c
    assert constraint_from_dict({"type": "ActuatorEnvelope"}) == ActuatorEnvelope()
    for d, name in [({"speed": 0.0}, "speed"), ({"speed": True}, "speed"), ({"reserve": 1.0}, "reserve"),
                    ({"error_radius": -1.0}, "error_radius"), ({"envelope": {"max_jerk": True}}, "max_jerk"),
                    ({"envelope": {"bogus": 1.0}}, "bogus"), ({"bogus": 1}, "bogus"),
                    ({"envelope": [1]}, "envelope")]:
        with pytest.raises(ValueError, match=name):
            constraint_from_dict({"type": "ActuatorEnvelope", **d})
    for kw, name in [({"speed": -1.0}, "speed"), ({"speed": float("nan")}, "speed"), ({"reserve": True}, "reserve"),
                     ({"reserve": 1.5}, "reserve"), ({"error_radius": float("inf")}, "error_radius"),
                     ({"envelope": {"max_speed": 3}}, "envelope")]:
        with pytest.raises(ValueError, match=f"'{name}'"):
            ActuatorEnvelope(**kw)


# ------------------------------------------------------------------------------------ picking v
def test_pick_speed_and_check_speed():
    pts = LOITER.limit_cycle()
    env = Envelope()
    v = pick_speed(LOITER, pts, env, 0.25, 0.1)
    # the speed band binds for this wide circle: (1 − ρ)·v_max − ε = 2.15 m/s, a bound with no margin,
    # which outward rounding cannot prove: the pick is the grid speed below it
    assert v == pytest.approx(2.10)
    check_speed(LOITER, pts, env, v, 0.25, 0.1)
    with pytest.raises(EnvelopeError, match="speed_hi"):
        check_speed(LOITER, pts, env, 2.5, 0.25, 0.1)
    # a tight turn-rate bound: v·κ ≤ 0.75·ω with κ = 1/8 on the circle ⇒ v ≤ 6ω; ω = 0.11 ⇒ v ≤ 0.66 m/s
    tight = Envelope(max_turn_rate=0.11)
    v = pick_speed(LOITER, pts, tight, 0.25, 0.05)
    assert v == pytest.approx(0.65)
    q = steady_inputs(LOITER, pts, speed=v)
    assert np.all(np.abs(q["z6"]) <= 0.75 * 0.11)
    with pytest.raises(EnvelopeError, match=r"turn_rate.*at y = \[.*v = 0\.65 m/s fits"):
        check_speed(LOITER, pts, tight, 1.0, 0.25, 0.05)
    # nothing fits: the band starts at 0.55 m/s, the turn rate allows 6·0.055 = 0.33 m/s
    with pytest.raises(EnvelopeError, match=r"turn_rate.*turn bounds hold up to v = 0\.30"):
        pick_speed(LOITER, pts, Envelope(max_turn_rate=0.055), 0.25, 0.05)
    with pytest.raises(ValueError, match="'reserve'"):
        pick_speed(LOITER, pts, env, 1.0, 0.1)
    with pytest.raises(ValueError, match="'cycle_points'"):
        pick_speed(LOITER, pts[:, :1], env)


def test_constant_speed_of_a_field_without_known_cycle():
    from followset.cycles import NoKnownCycleError
    from followset.fields import SympyField
    f = ConstantSpeed(SympyField("y2 + 1", "-y1"), 1.0)
    assert getattr(f, "period", None) is None
    assert f.cycle_point() is None
    with pytest.raises(NoKnownCycleError):
        f.limit_cycle()
    np.testing.assert_allclose(np.hypot(*f(np.array([[0.3, 2.0], [4.0, -1.0]])).T), 1.0, rtol=1e-12)
