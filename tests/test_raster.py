"""followset.raster: the one raster type (coverage, sweeps, depth) and the point lookup, against brute force."""

import numpy as np
import pytest

from followset.raster import BoxIndex, Raster, covered_sweeps, depth_raster
from followset.sivia import bisect

ROOT = np.array([[-4.0, 4.0], [-2.0, 6.0]])


def _dyadic_cells(rng, levels=(6, 8, 10), n=15):
    """Random dyadic cells of ROOT (``levels``: numbers of bisections), possibly overlapping."""
    out = []
    for lv in levels:
        boxes = ROOT[None].copy()
        for _ in range(lv):
            boxes = bisect(boxes)
        out.append(boxes[rng.choice(len(boxes), min(n, len(boxes)), replace=False)])
    return np.concatenate(out)


def _in_cells(points, cells):
    p = points[:, None, :]
    return np.any(np.all((cells[None, :, :, 0] <= p) & (p <= cells[None, :, :, 1]), axis=2), axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_union_coverage_of_cells_is_exact_and_of_boxes_conservative(seed):
    rng = np.random.default_rng(seed)
    cells = _dyadic_cells(rng)
    r = Raster.union(ROOT, cells)
    # every cell is covered (it is in the union); a cell of the finest level is covered iff its centre is in one
    assert r.covered_cells(cells).all()
    fine = ROOT[None].copy()
    for _ in range(10):
        fine = bisect(fine)
    truth = _in_cells(fine.mean(axis=2), cells)
    assert np.array_equal(r.covered_cells(fine), truth)
    assert truth.any() and not truth.all()
    # closed boxes: covered => every sampled point of the box lies in some cell (never a false yes)
    lo = rng.uniform(ROOT[:, 0], ROOT[:, 1] - 0.1, size=(400, 2))
    hi = lo + rng.uniform(0.0, 1.5, size=(400, 2))
    cov = r.covered(lo, hi)
    assert cov.any() and not cov.all()
    for i in np.nonzero(cov)[0]:
        pts = rng.uniform(lo[i], hi[i], size=(30, 2))
        corners = np.array([[lo[i, 0], lo[i, 1]], [hi[i, 0], hi[i, 1]], [lo[i, 0], hi[i, 1]], [hi[i, 0], lo[i, 1]]])
        assert _in_cells(np.concatenate([pts, corners]), cells).all()
    # non-finite and out-of-root boxes are never covered
    assert not r.covered(np.array([[np.nan, 0.0], [-10.0, 0.0]]), np.array([[1.0, 1.0], [-9.0, 1.0]])).any()


def test_remove_uncovers_exactly_the_removed_cells():
    rng = np.random.default_rng(4)
    cells = _dyadic_cells(rng, levels=(8,), n=100)
    r = Raster.fitting(ROOT, cells)
    ranges, on = r.placed(cells)
    assert on.all()
    r.build(ranges, np.ones(len(cells), bool))
    r.remove(ranges[:10])
    ok = r.covered_cells(cells)
    assert not ok[:10].any() and ok[10:].all()


def test_covered_sweeps_of_a_point_rectangle_is_the_cell_lookup():
    rng = np.random.default_rng(5)
    cells = _dyadic_cells(rng, levels=(8,), n=120)
    r = Raster.union(ROOT, cells)
    c = rng.uniform(ROOT[:, 0] + 0.3, ROOT[:, 1] - 0.3, size=(300, 2))
    Q = np.broadcast_to(np.eye(2), (300, 2, 2)).copy()
    e = np.full((300, 2), 1e-6)
    got = r.covered_sweeps(c, c, Q, e)
    # a tiny square is covered only if its centre is in the union (conservative), and is when well inside
    assert not np.any(got & ~_in_cells(c, cells))
    deep = _in_cells(c + 0.02, cells) & _in_cells(c - 0.02, cells) & _in_cells(c + [0.02, -0.02], cells) \
        & _in_cells(c + [-0.02, 0.02], cells)
    side = (ROOT[:, 1] - ROOT[:, 0]) / 16
    cell_of = np.floor((c - ROOT[:, 0]) / side)
    same = np.all(np.floor((c + 0.02 - ROOT[:, 0]) / side) == cell_of, axis=1) \
        & np.all(np.floor((c - 0.02 - ROOT[:, 0]) / side) == cell_of, axis=1)
    assert np.all(got[deep & same])


@pytest.mark.parametrize("seed", [0, 1])
def test_covered_sweeps_bounding_box_shortcut_changes_no_answer(seed):
    """The O(1) bounding-box acceptance gives the answers of the strip scan alone (run with the summed-area
    table of an all-bad raster, which never accepts), and every accepted sweep is in the union (dense samples
    of the polygon: convex combinations of its two rectangles)."""
    rng = np.random.default_rng(10 + seed)
    cells = np.concatenate([_dyadic_cells(rng, levels=(4,), n=12), _dyadic_cells(rng, levels=(6, 8), n=60)])
    r = Raster.union(ROOT, cells)
    M = 3000
    c0 = rng.uniform(ROOT[:, 0], ROOT[:, 1], size=(M, 2))
    c1 = c0 + rng.normal(scale=0.3, size=(M, 2))
    th = rng.uniform(0, 2 * np.pi, M)
    Q = np.stack([np.stack([np.cos(th), -np.sin(th)], 1), np.stack([np.sin(th), np.cos(th)], 1)], 1)
    e = rng.uniform(0.01, 0.4, size=(M, 2))
    got = r.covered_sweeps(c0, c1, Q, e)
    n = r.n.astype(np.int64)
    all_bad = np.outer(np.arange(n[0] + 1), np.arange(n[1] + 1)).astype(np.int64)
    ref = covered_sweeps(c0, c1, np.ascontiguousarray(Q), e, r.cumx, r.root, r.g.astype(float), n, all_bad)
    assert np.array_equal(got, ref)
    assert 0.05 < got.mean() < 0.95
    idx = np.nonzero(got)[0]
    lam = rng.uniform(0, 1, size=(len(idx), 40, 1))
    loc = rng.uniform(-1, 1, size=(len(idx), 40, 2)) * e[idx, None, :]
    pts = c0[idx, None] + lam * (c1 - c0)[idx, None] + np.einsum("nij,nkj->nki", Q[idx], loc)
    assert _in_cells(pts.reshape(-1, 2), cells).all()


def _depth_brute(bad):
    nx, ny = bad.shape
    out = np.full(bad.shape, -1)
    for i in range(nx):
        for j in range(ny):
            k = -1
            while True:
                i0, i1, j0, j1 = i - k - 1, i + k + 2, j - k - 1, j + k + 2
                if i0 < 0 or j0 < 0 or i1 > nx or j1 > ny or bad[i0:i1, j0:j1].any():
                    break
                k += 1
            out[i, j] = k
    return out


def test_depth_raster_is_the_chebyshev_depth_of_the_union():
    rng = np.random.default_rng(6)
    cells = _dyadic_cells(rng, levels=(6, 8), n=40)
    depth, x0, y0, gx, gy = depth_raster(cells, ROOT)
    r = Raster.union(ROOT, cells)
    assert (x0, y0, gx, gy) == (ROOT[0, 0], ROOT[1, 0], r.g[0], r.g[1])
    assert depth.dtype == np.int16 and depth.shape == tuple(r.n)
    assert np.array_equal(depth, _depth_brute(r.bad))
    assert depth.max() >= 1
    # sound for clearance: the pixel block of half-size depth around a pixel is in the union
    i, j = np.unravel_index(np.argmax(depth), depth.shape)
    k = int(depth[i, j])
    lo = np.array([x0 + (i - k) * gx, y0 + (j - k) * gy])
    hi = np.array([x0 + (i + k + 1) * gx, y0 + (j + k + 1) * gy])
    pts = rng.uniform(lo, hi, size=(500, 2))
    assert _in_cells(pts, cells).all()


def test_box_index_matches_brute_force_on_edges_and_non_finite_points():
    rng = np.random.default_rng(7)
    cells = _dyadic_cells(rng, levels=(4, 8, 12), n=50)
    idx = BoxIndex(cells, ROOT)
    pts = np.concatenate([rng.uniform(ROOT[:, 0], ROOT[:, 1], size=(3000, 2)),
                          cells[:, :, 0], cells[:, :, 1],                       # corners: shared edges
                          np.stack([cells[:, 0, 0], cells[:, 1, 1]], 1)])
    assert np.array_equal(idx.contains(pts), _in_cells(pts, cells))
    assert not idx.contains(np.array([[np.nan, 0.0], [np.inf, 1.0]])).any()
    assert idx.contains(pts.reshape(-1, 1, 2)).shape == (len(pts), 1)
    with pytest.raises(ValueError, match="points"):
        idx.contains(np.zeros((3, 3)))
    assert not BoxIndex(np.zeros((0, 2, 2)), ROOT).contains(pts).any()


def test_box_index_cache_follows_the_owner_attribute():
    class Owner:
        box = ROOT

    o = Owner()
    o.cells = ROOT[None].copy()
    a = BoxIndex.of(o, "cells")
    assert BoxIndex.of(o, "cells") is a and a.contains(np.array([[0.0, 0.0]]))[0]
    o.cells = np.zeros((0, 2, 2))
    assert not BoxIndex.of(o, "cells").contains(np.array([[0.0, 0.0]]))[0]


def test_cells_meeting_matches_brute_force():
    """cells_meeting marks exactly the cells owning a pixel of some (clipped) block."""
    from followset.raster import cells_meeting
    rng = np.random.default_rng(2)
    owner = rng.integers(-1, 30, (17, 23)).astype(np.int64)
    a = rng.integers(-3, 20, (12, 2)).astype(np.int64)
    b = a + rng.integers(0, 6, (12, 2)).astype(np.int64)
    hit = np.zeros(30, dtype=bool)
    cells_meeting(owner, a, b, hit)
    want = np.zeros(30, dtype=bool)
    for (a0, a1), (b0, b1) in zip(a, b):
        block = owner[max(a0, 0):max(min(b0, 17), 0), max(a1, 0):max(min(b1, 23), 0)].ravel()
        want[block[block >= 0]] = True
    np.testing.assert_array_equal(hit, want)
    assert want.any() and not want.all()
