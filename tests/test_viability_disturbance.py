"""The robust viable set (design docs/design/shield_proof.md §3.4, A7): viability of the flow
ẏ = Ψ_v(y) + d(t), |d(t)|₂ ≤ ε, Ψ_v = v·Ψ/|Ψ|, proved in the time s of Ψ (ds/dt = v/|Ψ|):

    dy/ds = Ψ(y) + (|Ψ(y)|/v)·d.

Every interval claim is re-checked in floats (RK4, small steps) against adversarial disturbances:
random piecewise-constant directions, pushes perpendicular to Ψ (both signs), along ±Ψ, and pushes
down the gradient of the distance to the boundary of the INSIDE paving and of V. The statement checked
is the one proved (followset.viability docstring): from a kept cell the path stays in the INSIDE
boxes, and at every s = kτ (s-time!) it lies in a kept cell.
"""

import math
import zlib

import mpmath
import numpy as np
import pytest
from scipy import ndimage

from followset import HitchAngle, Loiter, TankTrailer, Workspace, follow_set
from followset.validated import exp_upper, lognorm_upper
from followset.viability import flow_enclosures, split_cells, viable_set

#: the test problem: a Loiter field (limit cycle = the circle of radius 6 m), robot inside [-10, 10]²
FIELD = Loiter(center=(0.0, 0.0), radius=6.0, speed=1.0, gain=1.0)
HALF = 10.0            # [m] workspace half side
TOL = 1e-7             # [m] float slack of the containment checks (RK4 error ≪ this)


@pytest.fixture(scope="module")
def paving():
    return follow_set(FIELD, TankTrailer(), [Workspace(((-HALF, HALF), (-HALF, HALF))), HitchAngle(70.0)],
                      box=((-HALF, HALF), (-HALF, HALF)), eps=0.1)


@pytest.fixture(scope="module")
def sets(paving):
    """V for (ε [m/s], v [m/s]); keys (0.0, None) is the undisturbed set."""
    out = {}
    for eps, v in ((0.0, None), (0.01, 1.0), (0.02, 1.0), (0.04, 2.0)):
        out[eps, v] = viable_set(paving, cell_size=0.5, disturbance=eps, speed=v)
    return out


# ------------------------------------------------------------------ float model of the disturbed flow
def psi(y):
    return FIELD(y)


def perp(u):
    return np.stack([-u[..., 1], u[..., 0]], -1)


def unit(u):
    n = np.linalg.norm(u, axis=-1, keepdims=True)
    return np.where(n > 0, u / np.where(n > 0, n, 1.0), 0.0)


def rescaled(y, d, v):
    """dy/ds = Ψ(y) + (|Ψ(y)|/v)·d (d held): the disturbed Ψ_v-flow in the time of Ψ."""
    p = psi(y)
    return p + (np.linalg.norm(p, axis=-1, keepdims=True) / v) * d


def rk4_held(y, d, v, ds):
    k1 = rescaled(y, d, v)
    k2 = rescaled(y + 0.5 * ds * k1, d, v)
    k3 = rescaled(y + 0.5 * ds * k2, d, v)
    k4 = rescaled(y + ds * k3, d, v)
    return y + ds / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


class DistanceField:
    """Distance to the boundary of a union of boxes on a raster (scipy EDT), for outward pushes."""

    def __init__(self, contains, res=0.05):
        self.res = res
        self.n = int(round(2 * HALF / res))
        c = -HALF + (np.arange(self.n) + 0.5) * res
        X, Y = np.meshgrid(c, c, indexing="ij")
        mask = contains(np.stack([X, Y], -1).reshape(-1, 2)).reshape(self.n, self.n)
        dist = ndimage.distance_transform_edt(mask) * res
        self.gx, self.gy = np.gradient(dist, res)

    def outward(self, y):
        """Unit vectors along −∇dist (towards the nearest boundary)."""
        i = np.clip(((y - (-HALF)) / self.res).astype(int), 0, self.n - 1)
        g = np.stack([self.gx[i[:, 0], i[:, 1]], self.gy[i[:, 0], i[:, 1]]], 1)
        return -unit(g)


def disturbance(kind, y, eps, rng, state, out_inside=None, out_v=None):
    """The adversary's d (|d| = ε) at a switch time."""
    if kind == "random":
        return eps * unit(rng.normal(size=y.shape))
    if kind in ("perp+", "perp-"):
        return (1 if kind == "perp+" else -1) * eps * perp(unit(psi(y)))
    if kind in ("along+", "along-"):
        return (1 if kind == "along+" else -1) * eps * unit(psi(y))
    if kind == "out_inside":
        return eps * out_inside.outward(y)
    if kind == "out_v":
        return eps * out_v.outward(y)
    raise AssertionError(kind)


def near(contains, y, tol=TOL):
    """contains(y) up to tol (a point within tol of the closed set passes: the RK4 error)."""
    ok = contains(y)
    if not ok.all():
        bad = np.nonzero(~ok)[0]
        for dx in (-tol, tol):
            for dy in (-tol, tol):
                ok[bad] |= contains(y[bad] + np.array([dx, dy]))
    return ok


# ------------------------------------------------------------------ tests
def test_zero_disturbance_is_the_undisturbed_computation(paving, sets):
    rng = np.random.default_rng(0)
    cells = split_cells(paving.inside, 0.5)
    cells = cells[rng.choice(len(cells), 60, replace=False)]
    T = FIELD.period
    a = flow_enclosures(FIELD, cells, T / 6, T / 120)
    b = flow_enclosures(FIELD, cells, T / 6, T / 120, disturbance=0.0, speed=1.5)
    assert b.deviation is None
    for name in ("tube_lo", "tube_hi", "img_lo", "img_hi", "ok", "rect_c", "rect_Q", "rect_e", "chord"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
    V0 = sets[0.0, None]
    V = viable_set(paving, cell_size=0.5, disturbance=0.0, speed=1.5)
    assert V0.cells.tobytes() == V.cells.tobytes() and len(V0.cells) > 100
    assert (V.disturbance, V.speed) == (0.0, 1.5) and V.stats["disturbance"] == 0.0 and V.stats["speed"] == 1.5
    assert V.stats["disturbance_ratio"] == 0.0
    # a disturbance changes the result (the comparison above could not pass by accident)
    c = flow_enclosures(FIELD, cells, T / 6, T / 120, disturbance=0.02, speed=1.0)
    assert c.deviation is not None and np.all(c.deviation[c.ok] > 0)
    assert np.all(c.rect_e[c.ok & a.ok, -1] > a.rect_e[c.ok & a.ok, -1])


@pytest.mark.parametrize("kwargs, name", [
    (dict(disturbance=-0.1, speed=1.0), "disturbance"), (dict(disturbance=math.nan, speed=1.0), "disturbance"),
    (dict(disturbance=math.inf, speed=1.0), "disturbance"), (dict(disturbance=True, speed=1.0), "disturbance"),
    (dict(disturbance="0.1", speed=1.0), "disturbance"), (dict(disturbance=0.1), "speed"),
    (dict(disturbance=0.1, speed=0.0), "speed"), (dict(disturbance=0.1, speed=-1.0), "speed"),
    (dict(disturbance=0.1, speed=math.nan), "speed"), (dict(disturbance=0.0, speed=-2.0), "speed")])
def test_parameters_are_checked_and_named(paving, kwargs, name):
    cells = split_cells(paving.inside[:2], 0.5)
    with pytest.raises(ValueError, match=f"parameter '{name}'"):
        flow_enclosures(FIELD, cells, 1.0, 0.5, **kwargs)
    with pytest.raises(ValueError, match=f"viable_set: parameter '{name}'"):
        viable_set(paving, cell_size=0.5, **kwargs)


def test_exp_upper_and_lognorm_upper_are_upper_bounds():
    mpmath.mp.dps = 40
    rng = np.random.default_rng(1)
    x = np.concatenate([[0.0, 1e-300, 1e-12, 0.5, 1.0, 2.0, 30.0, 700.0], rng.uniform(0, 5, 200)])
    e = exp_upper(x)
    for xi, ei in zip(x, e):
        true = mpmath.exp(mpmath.mpf(float(xi)))
        assert mpmath.mpf(float(ei)) >= true and mpmath.mpf(float(ei)) <= true * (1 + mpmath.mpf(1e-13 * max(1.0, float(xi))))
    assert np.all(np.isinf(exp_upper(np.array([np.nan, np.inf, 710.0, -1.0]))))
    # μ₂ over interval matrices against sampled matrices (λ_max of the symmetric part)
    lo = rng.normal(size=(300, 4))
    hi = lo + rng.uniform(0, 0.5, size=(300, 4))
    J = np.stack([lo, hi], -1)
    mu = lognorm_upper(J)
    for _ in range(20):
        A = rng.uniform(lo, hi).reshape(-1, 2, 2)
        lam = np.linalg.eigvalsh(0.5 * (A + np.transpose(A, (0, 2, 1))))[:, -1]
        assert np.all(lam <= mu)
    point = lognorm_upper(np.stack([lo, lo], -1))
    A = lo.reshape(-1, 2, 2)
    lam = np.linalg.eigvalsh(0.5 * (A + np.transpose(A, (0, 2, 1))))[:, -1]
    assert np.all(point >= lam) and np.all(point - lam <= 1e-12 * (1 + np.abs(lam)))


def _in_sweep(y, c0, c1, Q, e, tol=TOL):
    """y in conv(c0 + Q[−e, e] ∪ c1 + Q[−e, e]) = {c0 + λ(c1 − c0) + Q·r : λ ∈ [0, 1], |r| ≤ e}."""
    a = np.einsum("nki,nk->ni", Q, y - c0)
    b = np.einsum("nki,nk->ni", Q, c1 - c0)
    lo, hi = np.zeros(len(y)), np.ones(len(y))
    for k in range(2):
        with np.errstate(divide="ignore", invalid="ignore"):
            l1, l2 = (a[:, k] - e[:, k] - tol) / b[:, k], (a[:, k] + e[:, k] + tol) / b[:, k]
        flat = np.abs(b[:, k]) < 1e-300
        lo = np.where(flat, lo, np.maximum(lo, np.minimum(l1, l2)))
        hi = np.where(flat, hi, np.minimum(hi, np.maximum(l1, l2)))
        lo = np.where(flat & (np.abs(a[:, k]) > e[:, k] + tol), 2.0, lo)
    return lo <= hi


@pytest.mark.parametrize("kind", ["random", "perp+", "perp-", "along+", "along-"])
def test_lohner_sets_tubes_and_sweeps_hold_disturbed_float_paths(paving, kind):
    eps, v = 0.02, 1.0
    rng = np.random.default_rng(zlib.crc32(kind.encode()))
    cells = split_cells(paving.inside, 0.5)
    cells = cells[rng.choice(len(cells), 40, replace=False)]
    T = FIELD.period
    horizon, dt, n_sub = T / 6, T / 120, 2
    fe = flow_enclosures(FIELD, cells, horizon, dt, n_sub=n_sub, disturbance=eps, speed=v)
    assert fe.ok.mean() > 0.9
    idx = np.nonzero(fe.ok)[0]
    owner, C0, C1, QQ, EE = fe.sweep_queries()
    J = fe.rect_c.shape[1] - 1
    h = horizon / J
    sub = 40                                              # RK4 steps per Taylor step
    ds = h / sub
    starts = rng.uniform(cells[idx, :, 0][:, None], cells[idx, :, 1][:, None], size=(len(idx), 6, 2))
    (x0, x1), (y0, y1) = cells[idx, 0].T, cells[idx, 1].T
    corners = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                        np.stack([x0, y1], 1)], 1)
    y = np.concatenate([starts, corners], 1).reshape(-1, 2)
    cell = np.repeat(idx, 10)
    for k in range(1, sub * J + 1):
        d = disturbance(kind, y, eps, rng, None)
        y = rk4_held(y, d, v, ds)
        j = (k - 1) // sub                                # Taylor step of this RK4 step
        col = min(int(((k - 0.5) * ds) / (h / n_sub)), fe.tube_lo.shape[1] - 1)
        assert np.all((fe.tube_lo[cell, col] - TOL <= y) & (y <= fe.tube_hi[cell, col] + TOL)), (kind, k)
        q = cell * (J + 1) + j
        assert _in_sweep(y, C0[q], C1[q], QQ[q], EE[q]).all(), (kind, k)
        if k % sub == 0:
            jj = k // sub
            r = np.einsum("ni,nij->nj", y - fe.rect_c[cell, jj], fe.rect_Q[cell, jj])
            assert np.all(np.abs(r) <= fe.rect_e[cell, jj] + TOL), (kind, jj)
    assert np.all((fe.img_lo[cell] - TOL <= y) & (y <= fe.img_hi[cell] + TOL))


@pytest.mark.parametrize("kind", ["random", "perp+", "perp-", "out_inside", "out_v"])
def test_robust_viable_set_holds_adversarial_float_paths(paving, sets, kind):
    """From random points of V(ε = 0.02 m/s, v = 1 m/s): three horizons in s-time against an adversary
    switching 40 times per horizon; INSIDE at every RK4 step (≤ 0.05 m apart), V at s = τ, 2τ, 3τ."""
    eps, v = 0.02, 1.0
    V = sets[eps, v]
    assert len(V.cells) > 0.5 * len(sets[0.0, None].cells)
    rng = np.random.default_rng(zlib.crc32(kind.encode()) + 1)
    cells = V.cells[rng.choice(len(V.cells), 300)]
    y = rng.uniform(cells[:, :, 0], cells[:, :, 1])
    out_inside = DistanceField(paving.contains) if kind == "out_inside" else None
    out_v = DistanceField(V.contains) if kind == "out_v" else None
    per_tau, switch = 200, 5
    ds = V.horizon / per_tau
    d = None
    for k in range(1, 3 * per_tau + 1):
        if (k - 1) % switch == 0:
            d = disturbance(kind, y, eps, rng, None, out_inside, out_v)
        y = rk4_held(y, d, v, ds)
        assert near(paving.contains, y).all(), f"{kind}: a path left INSIDE at s = {k * ds:.3f} s"
        if k % per_tau == 0:
            assert near(V.contains, y).all(), f"{kind}: a path is outside V at s = {k * ds:.3f} s"


def test_real_time_paths_stay_inside(paving, sets):
    """The same claim in real time t, without the rescaling: ẏ = v·Ψ/|Ψ| + d, |d| = ε perpendicular to Ψ
    (alternating sign every 2 s), until each path has covered three horizons of s = ∫ v/|Ψ| dt."""
    eps, v = 0.02, 1.0
    V = sets[eps, v]
    rng = np.random.default_rng(5)
    cells = V.cells[rng.choice(len(V.cells), 200)]
    y = rng.uniform(cells[:, :, 0], cells[:, :, 1])
    s = np.zeros(len(y))
    dt = 0.025                                             # [s] at v = 1 m/s: 2.5 cm between checks

    def f(y, sign):
        p = psi(y)
        n = np.linalg.norm(p, axis=-1, keepdims=True)
        return v * p / n + sign * eps * perp(p / n)

    k = 0
    while (s < 3 * V.horizon).any():
        sign = 1.0 if (k * dt) % 4.0 < 2.0 else -1.0
        k1 = f(y, sign); k2 = f(y + dt / 2 * k1, sign); k3 = f(y + dt / 2 * k2, sign); k4 = f(y + dt * k3, sign)
        s += dt * v / np.linalg.norm(psi(y), axis=1)       # ds/dt = v/|Ψ| (left rule: only a progress measure)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        k += 1
        assert near(paving.contains, y).all(), f"a real-time path left INSIDE at t = {k * dt:.2f} s"
    assert k > 100


def test_robust_sets_shrink_and_depend_on_eps_over_v_only(paving, sets):
    key = lambda V: set(map(bytes, V.cells.reshape(len(V.cells), -1).view(np.uint8).reshape(len(V.cells), -1)))
    V0, V1, V2 = sets[0.0, None], sets[0.01, 1.0], sets[0.02, 1.0]
    assert key(V1) <= key(V0) and key(V2) <= key(V1)
    assert V0.area >= V1.area >= V2.area > 0 and V2.area < V0.area
    # only ε/v enters the proof: (0.04, 2.0) gives the same cells as (0.02, 1.0), bit for bit
    assert sets[0.04, 2.0].cells.tobytes() == V2.cells.tobytes()
    assert sets[0.04, 2.0].stats["disturbance_ratio"] == V2.stats["disturbance_ratio"] > 0.02
    # a large disturbance leaves nothing (and does not crash)
    big = viable_set(paving, cell_size=0.5, disturbance=5.0, speed=1.0)
    assert len(big.cells) == 0 and big.area == 0.0 and big.stats["enclosure_failures"] > 0
    assert (big.disturbance, big.speed) == (5.0, 1.0)
