"""Soundness of the pavings, checked WITHOUT the interval code.

Every point sampled in an INSIDE box goes through plain-float γ(y) and exact
geometry (shapely polygons and segments, the hitch angle straight from x): it
must satisfy every constraint. Every point sampled in an OUTSIDE box must
violate one (touching counts as a collision) or have γ undefined (Ψ = 0).
The constraint specs below are written from the map constants, not read back
from the constraint objects.
"""

import json

import numpy as np
import pytest
import shapely

from followset import (HitchAngle, Obstacles, Paving, TankTrailer, VanDerPol, Workspace,
                       follow_set, gamma, internal_problem, paper_problem)
from followset.maps import PAPER_OBSTACLE, PAPER_WORKSPACE

N_INSIDE = 100_000    # uniform samples (area weighted) per case, plus corners and edge points
N_OUTSIDE = 50_000

CASES = {
    # name: (problem kwargs, eps, independent constraint spec)
    "internal": (internal_problem, 0.02,
                 {"hitch_deg": 70.0, "obstacles": [], "workspace": None}),
    "paper": (lambda: paper_problem(), 0.1,
              {"hitch_deg": None, "obstacles": [PAPER_OBSTACLE], "workspace": PAPER_WORKSPACE}),
    "paper_hitch": (lambda: paper_problem(hitch_bound=True), 0.1,
                    {"hitch_deg": 70.0, "obstacles": [PAPER_OBSTACLE], "workspace": PAPER_WORKSPACE}),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    make, eps, spec = CASES[request.param]
    kw = make()
    paving = follow_set(**kw, eps=eps)
    return request.param, kw, spec, paving


@pytest.fixture(scope="module")
def internal_paving():
    return follow_set(**internal_problem(), eps=0.02)


# ------------------------------------------------------------------ independent checker
def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def violations(field, robot: TankTrailer, spec, y):
    """Per point: dict constraint-name -> bool violated; plus 'undefined' (Ψ = 0)."""
    y = np.asarray(y, dtype=float)
    psi = field(y)
    undefined = ~np.any(psi != 0.0, axis=1)
    x = np.zeros((len(y), 5))
    x[~undefined] = gamma(field, y[~undefined], robot.hitch)
    assert np.all(np.isfinite(x))
    out = {"undefined": undefined}
    if spec["hitch_deg"] is not None:
        out["hitch"] = np.abs(wrap(x[:, 2] - x[:, 3])) > np.radians(spec["hitch_deg"])
    if not spec["obstacles"] and spec["workspace"] is None:
        return out, x
    parts = robot.parts(x)
    geoms = {"tank": shapely.polygons(parts["tank"]),
             "trailer": shapely.polygons(parts["trailer"]),
             "hitch": shapely.linestrings(parts["hitch"])}
    for k, obst in enumerate(spec["obstacles"]):
        poly = shapely.Polygon(obst)
        assert poly.is_valid
        shapely.prepare(poly)
        for name, g in geoms.items():
            out[f"obstacle{k}/{name}"] = shapely.intersects(g, poly)   # touching = collision
    if spec["workspace"] is not None:
        (x0, x1), (y0, y1) = spec["workspace"]
        ws = shapely.box(x0, y0, x1, y1)
        shapely.prepare(ws)
        for name, g in geoms.items():
            out[f"workspace/{name}"] = ~shapely.covers(ws, g)          # closed workspace
    for k, v in out.items():
        out[k] = v & ~undefined if k != "undefined" else v
    return out, x


def sample_boxes(boxes, n, rng, boundary=True, per_box=4):
    """n area-weighted uniform points in the union of boxes, plus ``per_box`` uniform points
    in every box (small boxes crowd at constraint boundaries), every box's 4 corners and
    one random point on each of its 4 edges."""
    lo, hi = boxes[:, :, 0], boxes[:, :, 1]
    area = np.prod(hi - lo, axis=1)
    pick = rng.choice(len(boxes), size=n, p=area / area.sum())
    pts = [lo[pick] + rng.random((n, 2)) * (hi[pick] - lo[pick])]
    for _ in range(per_box):
        pts.append(lo + rng.random(lo.shape) * (hi - lo))
    if boundary:
        for cx in (0, 1):
            for cy in (0, 1):
                pts.append(np.stack([boxes[:, 0, cx], boxes[:, 1, cy]], axis=1))
        for axis in (0, 1):
            for side in (0, 1):
                p = lo + rng.random(lo.shape) * (hi - lo)
                p[:, axis] = boxes[:, axis, side]
                pts.append(p)
    return np.concatenate(pts)


def _problem_matches_spec(kw, spec):
    """The constraints follow_set got are the ones the independent checker tests."""
    kinds = {type(c) for c in kw["constraints"]}
    assert (HitchAngle in kinds) == (spec["hitch_deg"] is not None)
    assert (Obstacles in kinds) == bool(spec["obstacles"])
    assert (Workspace in kinds) == (spec["workspace"] is not None)
    for c in kw["constraints"]:
        if isinstance(c, HitchAngle):
            assert c.max_deg == spec["hitch_deg"]
        if isinstance(c, Workspace):
            assert np.array_equal(np.array(c.bounds), np.array(spec["workspace"]))
        if isinstance(c, Obstacles):
            assert len(c.polygons) == len(spec["obstacles"])
            for got, want in zip(c.polygons, spec["obstacles"]):
                assert shapely.Polygon(got).equals(shapely.Polygon(want))


def _describe(name, y, x, viol, idx):
    bad = [k for k, v in viol.items() if v[idx]]
    return (f"{name}: y = {y[idx].tolist()!r}, x = {x[idx].tolist()!r}, "
            f"hitch angle = {np.degrees(wrap(x[idx, 2] - x[idx, 3])):.12f} deg, violated: {bad}")


# ------------------------------------------------------------------ the soundness tests
def test_inside_boxes_are_safe(case):
    name, kw, spec, paving = case
    _problem_matches_spec(kw, spec)
    assert len(paving.inside) > 1000
    assert paving.inside_area > 0.5 * paving.total_area
    rng = np.random.default_rng(2024)
    y = sample_boxes(paving.inside, N_INSIDE, rng)
    assert len(y) >= N_INSIDE
    assert np.all(paving.contains(y[::25]))
    viol, x = violations(kw["field"], kw["robot"], spec, y)
    unsafe = np.zeros(len(y), dtype=bool)
    for v in viol.values():
        unsafe |= v
    if unsafe.any():
        i = int(np.argmax(unsafe))
        pytest.fail(f"{int(unsafe.sum())} of {len(y)} INSIDE points are unsafe; first: "
                    + _describe(name, y, x, viol, i))
    # the samples probe the constraint boundaries (so the check above could fail)
    if spec["hitch_deg"] is not None:
        assert np.abs(np.degrees(wrap(x[:, 2] - x[:, 3]))).max() > spec["hitch_deg"] - 5.0
    if spec["obstacles"]:
        parts = kw["robot"].parts(x)
        obst = shapely.Polygon(spec["obstacles"][0])
        clearance = min(shapely.distance(shapely.polygons(parts["tank"]), obst).min(),
                        shapely.distance(shapely.polygons(parts["trailer"]), obst).min())
        assert 0.0 < clearance < 0.05


def test_outside_boxes_are_unsafe(case):
    name, kw, spec, paving = case
    assert len(paving.outside) > 100
    rng = np.random.default_rng(7)
    y = sample_boxes(paving.outside, N_OUTSIDE, rng)
    viol, x = violations(kw["field"], kw["robot"], spec, y)
    unsafe = np.zeros(len(y), dtype=bool)
    for v in viol.values():
        unsafe |= v
    if not unsafe.all():
        i = int(np.argmin(unsafe))
        pytest.fail(f"{int((~unsafe).sum())} of {len(y)} OUTSIDE points are safe; first: "
                    + _describe(name, y, x, viol, i))


def test_undecided_boxes_are_small(case):
    _, _, _, paving = case
    w = paving.undecided[:, :, 1] - paving.undecided[:, :, 0]
    assert np.all(w.max(axis=1) <= paving.eps)


# ------------------------------------------------------------------ paving structure
def _grid_counts(paving, boxes, cw, n):
    """How many boxes cover each cell of the finest dyadic grid."""
    root = paving.box
    k = (boxes - root[None, :, :1]) / cw[None, :, None]          # (K, 2, 2) cell indices
    ki = np.rint(k).astype(np.int64)
    assert np.abs(k - ki).max() < 1e-9, "box corners must sit on the dyadic grid"
    assert ki.min() >= 0 and ki[:, 0].max() <= n[0] and ki[:, 1].max() <= n[1]
    D = np.zeros((n[0] + 1, n[1] + 1), dtype=np.int64)
    i0, i1, j0, j1 = ki[:, 0, 0], ki[:, 0, 1], ki[:, 1, 0], ki[:, 1, 1]
    for a, b, s in ((i0, j0, 1), (i1, j0, -1), (i0, j1, -1), (i1, j1, 1)):
        np.add.at(D, (a, b), s)
    return np.cumsum(np.cumsum(D, axis=0), axis=1)[:n[0], :n[1]]


def test_paving_tiles_the_search_box(case):
    name, kw, _, paving = case
    np.testing.assert_array_equal(paving.box, np.asarray(kw["box"], float))
    total = paving.inside_area + paving.undecided_area + paving.outside_area
    assert abs(total - paving.total_area) <= 1e-9 * paving.total_area
    allb = np.concatenate([paving.inside, paving.undecided, paving.outside])
    assert np.all(allb[:, :, 0] < allb[:, :, 1])
    assert np.all(allb[:, :, 0] >= paving.box[None, :, 0])
    assert np.all(allb[:, :, 1] <= paving.box[None, :, 1])
    # exact: every cell of the finest grid is covered by exactly one box
    cw = (allb[:, :, 1] - allb[:, :, 0]).min(axis=0)
    n = np.rint((paving.box[:, 1] - paving.box[:, 0]) / cw).astype(int)
    counts = [_grid_counts(paving, b, cw, n) for b in (paving.inside, paving.undecided, paving.outside)]
    total_count = sum(counts)
    assert total_count.min() == 1 and total_count.max() == 1
    # sample check: points strictly inside OUTSIDE boxes are not in any INSIDE box
    rng = np.random.default_rng(3)
    out = paving.outside
    pick = rng.integers(0, len(out), 20_000)
    lo, hi = out[pick, :, 0], out[pick, :, 1]
    p = lo + (0.01 + 0.98 * rng.random((len(pick), 2))) * (hi - lo)
    assert not paving.contains(p).any()
    np.testing.assert_array_equal(paving.classify(p), 0)


def _in_boxes_bruteforce(boxes, pts, chunk=1000):
    hit = np.zeros(len(pts), dtype=bool)
    for s in range(0, len(pts), chunk):
        p = pts[s:s + chunk, None, :]
        inb = ((boxes[None, :, 0, 0] <= p[..., 0]) & (p[..., 0] <= boxes[None, :, 0, 1])
               & (boxes[None, :, 1, 0] <= p[..., 1]) & (p[..., 1] <= boxes[None, :, 1, 1]))
        hit[s:s + chunk] = inb.any(axis=1)
    return hit


@pytest.mark.parametrize("which", ["internal", "paper"])
def test_contains_only_inside_boxes(which, internal_paving):
    paving = internal_paving if which == "internal" else follow_set(**paper_problem(), eps=0.1)
    rng = np.random.default_rng(11)
    b = paving.box
    uniform = b[:, 0] + rng.random((6000, 2)) * (b[:, 1] - b[:, 0])
    allb = np.concatenate([paving.inside, paving.undecided, paving.outside])
    on_edges = sample_boxes(allb[rng.integers(0, len(allb), 1500)], 10, rng)   # corners + edges
    beyond = np.array([[b[0, 1] + 1e-9, 0.0], [b[0, 0] - 1.0, b[1, 0]], [b[0, 0], b[1, 1] + 1e-9]])
    pts = np.concatenate([uniform, on_edges, beyond])
    want = _in_boxes_bruteforce(paving.inside, pts)
    got = paving.contains(pts)
    np.testing.assert_array_equal(got, want)
    assert want.sum() > 1000 and (~want).sum() > 100
    cls = paving.classify(pts)
    np.testing.assert_array_equal(cls == 2, want)
    np.testing.assert_array_equal(cls == 0, _in_boxes_bruteforce(paving.outside, pts) & ~want)
    assert paving.contains(pts.reshape(-1, 1, 2)).shape == (len(pts), 1)


def test_contains_non_finite_points_is_false(internal_paving):
    pts = np.array([[np.nan, 0.0], [0.0, np.inf], [-np.inf, np.nan], [0.5, 0.5]])
    got = internal_paving.contains(pts)
    np.testing.assert_array_equal(got[:3], False)
    np.testing.assert_array_equal(internal_paving.classify(pts)[:3], 1)


# ------------------------------------------------------------------ files
def test_save_load_round_trip(internal_paving, tmp_path):
    p = internal_paving
    path = p.save(tmp_path / "internal.npz")
    q = Paving.load(path)
    for k in ("inside", "undecided", "outside", "box"):
        np.testing.assert_array_equal(getattr(q, k), getattr(p, k))
    assert q.eps == p.eps
    assert q.field == p.field and q.robot == p.robot
    assert tuple(q.constraints) == tuple(p.constraints)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-4, 4, (5000, 2))
    np.testing.assert_array_equal(q.contains(pts), p.contains(pts))


def test_load_rejects_altered_arrays(internal_paving, tmp_path):
    path = internal_paving.save(tmp_path / "internal.npz")
    with np.load(path, allow_pickle=False) as d:
        arrays = {k: d[k].copy() for k in d.files}
    manifest = json.loads(bytes(arrays["manifest"]).decode())
    assert "arrays_sha256" in manifest
    arrays["outside"][3, 1, 0] = np.nextafter(arrays["outside"][3, 1, 0], -np.inf)  # one float, 1 ulp
    np.savez_compressed(path, **arrays)      # same manifest, same path
    with pytest.raises(ValueError, match="sha256|hash"):
        Paving.load(path)


# ------------------------------------------------------------------ time scaling
def test_field_speed_does_not_change_paving(internal_paving):
    kw = internal_problem()
    assert kw["field"] == VanDerPol(mu=1.0, scale=1.0)
    fast = follow_set(**dict(kw, field=VanDerPol(mu=1.0, scale=1.0, speed=3.0)), eps=0.02)
    for k in ("inside", "undecided", "outside"):
        np.testing.assert_array_equal(getattr(fast, k), getattr(internal_paving, k), err_msg=k)


# ------------------------------------------------------------------ bad input
GOOD = internal_problem()


@pytest.mark.parametrize("kwargs,words", [
    ({"eps": 0.0}, ["eps", "0"]),
    ({"eps": -0.5}, ["eps", "-0.5"]),
    ({"eps": float("nan")}, ["eps", "nan"]),
    ({"eps": "small"}, ["eps", "small"]),
    ({"box": ((float("nan"), 1.0), (0.0, 1.0))}, ["box", "nan"]),
    ({"box": ((1.0, -1.0), (0.0, 1.0))}, ["box", "1.0", "-1.0"]),
    ({"box": ((0.0, 0.0), (0.0, 1.0))}, ["box", "0.0"]),
    ({"box": ((0.0, 1.0),)}, ["box"]),
    ({"constraints": ["no hitting"]}, ["constraints[0]", "no hitting"]),
    ({"constraints": [HitchAngle(70.0), object()]}, ["constraints[1]", "object"]),
    ({"field": "vdp"}, ["field", "str"]),
    ({"robot": 1.0}, ["robot", "float"]),
])
def test_follow_set_bad_input(kwargs, words):
    kw = dict(GOOD, eps=0.5)
    kw.update(kwargs)
    with pytest.raises(ValueError) as exc:
        follow_set(**kw)
    msg = str(exc.value).lower()
    for w in words:
        assert w.lower() in msg, f"{w!r} not in {exc.value}"


@pytest.mark.parametrize("polys,words", [
    ([[(0.0, 0.0), (1.0, 1.0)]], ["polygon 0", "3 vertices", "2"]),
    # an asymmetric bow-tie (net area -2): edges 0 and 2 cross at (2/3, 2/3)
    ([[(0.0, 0.0), (1.0, 0.0), (2.0, 2.0)], [(0.0, 0.0), (2.0, 2.0), (2.0, 0.0), (0.0, 1.0)]],
     ["polygon 1", "self-intersecting"]),
    ([[(0.0, 0.0), (2.0, 2.0), (2.0, 0.0), (0.0, 1.0)]], ["polygon 0", "edges 0 and 2"]),
    ([[(0.0, 0.0), (1.0, 0.0), (float("nan"), 1.0)]], ["polygon 0", "nan"]),
    ([[(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]], ["polygon 0", "zero area"]),
])
def test_bad_obstacle_polygons(polys, words):
    with pytest.raises(ValueError) as exc:
        Obstacles(polys)
    msg = str(exc.value).lower()
    for w in words:
        assert w.lower() in msg, f"{w!r} not in {exc.value}"


def test_symmetric_bow_tie_rejected():
    """Zero net area and self-intersecting: either reason is a correct rejection."""
    with pytest.raises(ValueError, match=r"Obstacles: polygon 0: (zero area|self-intersecting)"):
        Obstacles([[(0.0, 0.0), (1.0, 1.0), (1.0, 0.0), (0.0, 1.0)]])


@pytest.mark.parametrize("make,words", [
    (lambda: HitchAngle(95.0), ["max_deg", "95"]),
    (lambda: HitchAngle(0.0), ["max_deg", "0"]),
    (lambda: HitchAngle(float("nan")), ["max_deg", "nan"]),
    (lambda: Workspace(((0.0, -1.0), (0.0, 1.0))), ["bounds", "-1.0"]),
    (lambda: Workspace(((0.0, float("nan")), (0.0, 1.0))), ["bounds", "nan"]),
])
def test_bad_constraint_parameters(make, words):
    with pytest.raises(ValueError) as exc:
        make()
    msg = str(exc.value).lower()
    for w in words:
        assert w.lower() in msg, f"{w!r} not in {exc.value}"
