"""The robust follow set (design S4 §3.4, assumption A6): γ enclosed for every tracking error.

``BoxEnclosure(..., error=(e_max, ed_max))`` encloses x = Φ(y, Ψ + e, JΨ·(Ψ + e) + ė) for
y in a box, e ∈ [−e_max, e_max]², ė ∈ [−ed_max, ed_max]². Checked here:

* ``error=None`` is the nominal enclosure bit for bit (against a frozen copy of the nominal
  formulas written out below, attribute by attribute, on a few hundred boxes);
* soundness WITHOUT the interval code: dense float samples of (y, e, ė) pushed through the
  float Φ (:func:`followset.flatness.phi`) and the float robot geometry
  (:meth:`followset.robot.TankTrailer.parts`, the corners of :mod:`followset.geometry`)
  lie inside every enclosure (heading, tank heading, tan δ, hitch polynomial, part corners);
* a SIVIA run with an error near an obstacle: every INSIDE box's dense samples are safe by
  float geometry (SAT separation of :mod:`followset.geometry`, corners in the workspace,
  the hitch angle from x), while the nominal paving has INSIDE boxes that some error
  makes unsafe (the error really is enclosed, not ignored);
* monotonicity: verdicts with an error are never better than without;
* bad ``error`` values are refused naming 'error'.
"""

import json
import math
import time

import numpy as np
import pytest

from followset import (HitchAngle, Loiter, Obstacles, Paving, TankTrailer, VanDerPol, Workspace,
                       classify_boxes, follow_set)
from followset import interval as ia
from followset.constraints import Verdict
from followset.enclosure import BoxEnclosure, check_error, cos_sin_of_atan, unit_vector_range
from followset.flatness import phi
from followset.geometry import polygon_normals, separation
from followset.maps import PAPER_OBSTACLE, PAPER_WORKSPACE

ROBOT = TankTrailer()                                  # ℓ = 1 m, tank 1 × 0.6 m, trailer 0.6 × 0.4 m
#: the paper map's backup field (followset/data/maps/paper.json): |Ψ| ≈ 0.05·|y| m/s
PAPER_FIELD = VanDerPol(mu=1.0, scale=0.1, speed=0.05)
#: a Loiter at 2 m/s on its circle (about 2 m/s near it: the constant-speed stand-in)
LOITER = Loiter(center=(0.0, 0.0), radius=10.0, speed=2.0)
TAN70_SQ = math.tan(math.radians(70.0)) ** 2           # a float tan²θ for the hitch polynomial
TOL = 1e-9                                             # float slack of the reference computation


def _boxes(rng, n, lo, hi, wmin, wmax, keep=None):
    """n random boxes (n, 2, 2) with corners in [lo, hi]² and sides in [wmin, wmax] [m]."""
    out = []
    while len(out) < n:
        c = rng.uniform(lo, hi, 2)
        w = rng.uniform(wmin, wmax, 2)
        b = np.stack([c - w / 2, c + w / 2], axis=1)
        if keep is None or keep(b):
            out.append(b)
    return np.array(out)


def _intervals(boxes):
    return ia.Interval(boxes[:, 0, 0], boxes[:, 0, 1]), ia.Interval(boxes[:, 1, 0], boxes[:, 1, 1])


def _away_from(center, r):
    return lambda b: np.hypot(*(b.mean(axis=1) - np.asarray(center))) > r


# ------------------------------------------------------------------ error=None: the nominal code, frozen
def _nominal_reference(field, robot, y1, y2):
    """The nominal enclosure as it was before the error argument (written out, not imported)."""
    psi = field.interval_centered("psi", y1, y2)
    det, n2 = field.interval_centered("curvature_terms", y1, y2)
    n2 = ia.Interval(np.maximum(n2.lo, 0.0), n2.hi)
    P, Q = psi
    defined = (P.lo > 0) | (P.hi < 0) | (Q.lo > 0) | (Q.hi < 0)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        t = (robot.hitch * det) / (n2 * ia.sqrt(n2))
    bad = ~(n2.lo > 0) | np.isnan(t.lo) | np.isnan(t.hi)
    tan = ia.Interval(np.where(bad, -np.inf, t.lo), np.where(bad, np.inf, t.hi))
    u1, u2 = unit_vector_range(P, Q)
    c, s = cos_sin_of_atan(tan)
    d1, d2 = c * u1 - s * u2, c * u2 + s * u1
    d1 = ia.Interval(np.maximum(d1.lo, -1.0), np.minimum(d1.hi, 1.0))
    d2 = ia.Interval(np.maximum(d2.lo, -1.0), np.minimum(d2.hi, 1.0))
    ell = robot.hitch
    g = field.interval_centered("hitch_poly", y1, y2, ia.Interval(ell) * ell, ia.Interval(TAN70_SQ))[0]
    parts = {"trailer": (y1, y2, u1, u2), "hitch": (y1 + (0.5 * ell) * u1, y2 + (0.5 * ell) * u2, u1, u2),
             "tank": (y1 + ell * u1, y2 + ell * u2, d1, d2)}
    return {"psi": psi, "curvature_terms": (det, n2), "defined": defined, "tan_hitch": tan,
            "heading": (u1, u2), "tank_heading": (d1, d2), "hitch_poly": g, "parts": parts}


def _same(a: ia.Interval, b: ia.Interval) -> bool:
    return np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi)


@pytest.mark.parametrize("field", [PAPER_FIELD, LOITER], ids=["vanderpol", "loiter"])
def test_error_none_is_the_nominal_enclosure_bit_for_bit(field):
    rng = np.random.default_rng(11)
    boxes = np.concatenate([_boxes(rng, 200, -25, 25, 0.01, 1.0), _boxes(rng, 100, -3, 3, 0.01, 2.0)])  # some hold Ψ = 0
    y1, y2 = _intervals(boxes)
    ref = _nominal_reference(field, ROBOT, y1, y2)
    tan_sq = ia.Interval(TAN70_SQ)
    for enc in (BoxEnclosure(field, ROBOT, y1, y2), BoxEnclosure(field, ROBOT, y1, y2, error=None)):
        assert enc.error is None
        assert all(_same(a, b) for a, b in zip(enc.psi, ref["psi"]))
        assert all(_same(a, b) for a, b in zip(enc.curvature_terms, ref["curvature_terms"]))
        assert np.array_equal(enc.defined, ref["defined"])
        assert not enc.defined.all() and enc.defined.any()            # both kinds of boxes are in the batch
        assert _same(enc.tan_hitch, ref["tan_hitch"])
        assert all(_same(a, b) for a, b in zip(enc.heading, ref["heading"]))
        assert all(_same(a, b) for a, b in zip(enc.tank_heading, ref["tank_heading"]))
        assert _same(enc.hitch_poly(tan_sq), ref["hitch_poly"])
        parts = {p.name: p for p in enc.parts()}
        assert [p.name for p in enc.parts()] == ["trailer", "hitch", "tank"]
        for name, (c1, c2, a1, a2) in ref["parts"].items():
            p = parts[name]
            assert _same(p.c1, c1) and _same(p.c2, c2) and _same(p.a1, a1) and _same(p.a2, a2)
    # and the verdicts of the pipeline
    cons = [Obstacles([PAPER_OBSTACLE]), Workspace(PAPER_WORKSPACE), HitchAngle(70.0)]
    assert np.array_equal(classify_boxes(field, ROBOT, cons, boxes), classify_boxes(field, ROBOT, cons, boxes, None))


# ------------------------------------------------------------------ soundness against floats
def _samples(y_box, e, ed, n, rng):
    """(y, e, ė) float samples: the box's corners × the error boxes' corners, plus uniform points."""
    lo, hi = y_box[:, 0], y_box[:, 1]
    sq = np.array([[sx, sy] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)])
    ys = [np.array([[y_box[0, i], y_box[1, j]] for i in (0, 1) for j in (0, 1)])]
    ys.append(lo + rng.random((n, 2)) * (hi - lo))
    Y = np.concatenate(ys)
    # every y with: corners of the e box × corners of the ė box, and random (e, ė) in the boxes
    k = len(Y)
    Yc = np.repeat(Y, 16, axis=0)
    Ec = np.tile(np.repeat(sq, 4, axis=0), (k, 1)) * e
    Dc = np.tile(np.tile(sq, (4, 1)), (k, 1)) * ed
    Yr = np.repeat(Y, 8, axis=0)
    Er = rng.uniform(-1, 1, (8 * k, 2)) * e
    Dr = rng.uniform(-1, 1, (8 * k, 2)) * ed
    return np.concatenate([Yc, Yr]), np.concatenate([Ec, Er]), np.concatenate([Dc, Dr])


def _state(field, y, e, ed):
    """Float x = Φ(y, Ψ + e, JΨ·(Ψ + e) + ė) (Prop. 3) and ẏ, ÿ."""
    yd = field(y) + e
    ydd = np.einsum("nij,nj->ni", field.jacobian(y), yd) + ed
    return phi(y, yd, ydd, ROBOT.hitch), yd, ydd


def _inside(iv: ia.Interval, x, rows):
    lo, hi = iv.lo[rows], iv.hi[rows]
    tol = TOL * (1.0 + np.abs(x))
    return (lo - tol <= x) & (x <= hi + tol)


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _float_parts(x):
    """Float corners by part (name -> (..., k, 2)) from the float geometry (corners_row)."""
    return ROBOT.parts(x)


CASES = {
    # name: field, box region (lo, hi), keep-away radius around Ψ = 0 [m], error (e_max, ed_max)
    "vanderpol-0.05": (PAPER_FIELD, (-22.0, 22.0), 6.0, (0.05, 0.07)),
    "vanderpol-0.02": (PAPER_FIELD, (-22.0, 22.0), 3.0, (0.02, 0.01)),
    "loiter-0.2": (LOITER, (-14.0, 14.0), 3.0, (0.2, 0.28)),
    "loiter-0.1": (LOITER, (-14.0, 14.0), 1.0, (0.1, 0.14)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_robust_enclosure_holds_float_samples(case):
    field, (lo, hi), r0, err = CASES[case]
    rng = np.random.default_rng(list(CASES).index(case) + 100)
    boxes = _boxes(rng, 120, lo, hi, 0.02, 0.6, keep=_away_from((0.0, 0.0), r0))
    y1, y2 = _intervals(boxes)
    enc = BoxEnclosure(field, ROBOT, y1, y2, error=err)
    nominal = BoxEnclosure(field, ROBOT, y1, y2)
    assert enc.error == err
    assert enc.defined.all()          # |ẏ| > 0 proved on these boxes (|Ψ| well above |e|)
    tan_sq = ia.Interval(TAN70_SQ)
    g = enc.hitch_poly(tan_sq)
    parts = {p.name: p for p in enc.parts()}
    widened = 0
    for b in range(len(boxes)):
        y, e, ed = _samples(boxes[b], err[0], err[1], 24, rng)
        x, yd, ydd = _state(field, y, e, ed)
        rows = np.full(len(y), b)
        # the Ψ enclosure is Ψ's (no error)
        psi = field(y)
        assert _inside(enc.psi[0], psi[:, 0], rows).all() and _inside(enc.psi[1], psi[:, 1], rows).all()
        # heading u = (cos x4, sin x4), tank heading (cos x3, sin x3)
        for iv, val in ((enc.heading[0], np.cos(x[:, 3])), (enc.heading[1], np.sin(x[:, 3])),
                        (enc.tank_heading[0], np.cos(x[:, 2])), (enc.tank_heading[1], np.sin(x[:, 2]))):
            assert _inside(iv, val, rows).all(), case
        # tan δ, δ = x3 − x4 straight from x (forward branch: |δ| < 90°)
        delta = _wrap(x[:, 2] - x[:, 3])
        assert np.all(np.abs(delta) < np.pi / 2)
        assert _inside(enc.tan_hitch, np.tan(delta), rows).all(), case
        # det(ẏ, ÿ), |ẏ|² and the hitch polynomial ℓ²det² − tan²θ|ẏ|⁶
        det = yd[:, 0] * ydd[:, 1] - yd[:, 1] * ydd[:, 0]
        n2 = (yd**2).sum(1)
        assert _inside(enc.curvature_terms[0], det, rows).all() and _inside(enc.curvature_terms[1], n2, rows).all()
        gf = ROBOT.hitch**2 * det**2 - TAN70_SQ * n2**3
        assert _inside(g, gf, rows).all(), case
        # part corners: each float corner in the interval corner with the same (±length, ±width) signs
        fp = _float_parts(x)
        for name, key in (("tank", "tank"), ("trailer", "trailer")):
            p = parts[name]
            axis = np.stack([np.cos(x[:, 2 if name == "tank" else 3]), np.sin(x[:, 2 if name == "tank" else 3])], 1)
            centre = x[:, :2] if name == "tank" else y
            icorners = p.corners()     # order: (+l, +w), (+l, −w), (−l, +w), (−l, −w)
            for k in range(4):
                c = fp[key][:, k]
                rel = c - centre
                sl = np.sign((rel * axis).sum(1))
                sw = np.sign(rel[:, 1] * axis[:, 0] - rel[:, 0] * axis[:, 1])
                idx = np.where(sl > 0, np.where(sw > 0, 0, 1), np.where(sw > 0, 2, 3))
                for j in range(4):
                    sel = idx == j
                    X, Y = icorners[j]
                    assert _inside(X, c[sel, 0], rows[sel]).all() and _inside(Y, c[sel, 1], rows[sel]).all(), \
                        (case, name, j)
        h = parts["hitch"].corners()   # (+l): tank centre, (−l): trailer centre
        assert _inside(h[0][0], fp["hitch"][:, 1, 0], rows).all() and _inside(h[0][1], fp["hitch"][:, 1, 1], rows).all()
        assert _inside(h[1][0], fp["hitch"][:, 0, 0], rows).all() and _inside(h[1][1], fp["hitch"][:, 0, 1], rows).all()
        # the nominal enclosure alone would not do: some sample leaves its tan δ or heading range
        widened += int((~_inside(nominal.tan_hitch, np.tan(delta), rows)).any()
                       or (~_inside(nominal.heading[0], np.cos(x[:, 3]), rows)).any())
    assert widened > len(boxes) // 2, f"{case}: the error hardly moves the samples ({widened} boxes)"


# ------------------------------------------------------------------ SIVIA with an error, checked by floats
REGION = ((3.0, 17.0), (-9.0, 9.0))        # the paper obstacle and an arc of the Loiter circle (radius 10)
CONSTRAINTS = [Obstacles([PAPER_OBSTACLE]), Workspace(PAPER_WORKSPACE), HitchAngle(70.0)]
ERROR = (0.2, 0.28)


def _float_violations(field, y, e, ed):
    """Per sample: violated (overlap with the obstacle, a corner outside the workspace, hitch > 70°)."""
    x, _, _ = _state(field, y, e, ed)
    parts = ROBOT.parts(x)
    obst = np.asarray(PAPER_OBSTACLE, float)
    if _cross(obst[1] - obst[0], obst[2] - obst[1]) < 0:
        obst = obst[::-1]
    nrm = polygon_normals(obst)
    hit = np.zeros(len(y), bool)
    for name in ("tank", "trailer", "hitch"):
        hit |= separation(parts[name], obst, nrm) <= 0.0          # touching counts
    (x0, x1), (y0, y1) = PAPER_WORKSPACE
    corners = np.concatenate([parts["tank"], parts["trailer"]], axis=1)
    out = ((corners[..., 0] < x0) | (corners[..., 0] > x1) | (corners[..., 1] < y0) | (corners[..., 1] > y1)).any(1)
    hitch = np.abs(_wrap(x[:, 2] - x[:, 3])) > math.radians(70.0)
    return hit | out | hitch


@pytest.fixture(scope="module")
def pavings():
    t0 = time.perf_counter()
    nominal = follow_set(LOITER, ROBOT, CONSTRAINTS, box=REGION, eps=0.25)
    robust = follow_set(LOITER, ROBOT, CONSTRAINTS, box=REGION, eps=0.25, error=ERROR)
    return nominal, robust, time.perf_counter() - t0


def test_paper_obstacle_is_convex():
    """The float check below uses SAT, exact for convex shapes only."""
    P = np.asarray(PAPER_OBSTACLE, float)
    cr = [_cross(P[(i + 1) % 5] - P[i], P[(i + 2) % 5] - P[(i + 1) % 5]) for i in range(5)]
    assert all(c > 0 for c in cr) or all(c < 0 for c in cr)


def test_sivia_with_error_inside_boxes_are_safe_for_every_sampled_error(pavings):
    nominal, robust, _ = pavings
    assert robust.error == ERROR and nominal.error is None
    assert len(robust.inside) > 50
    assert 0 < robust.inside_area < nominal.inside_area
    rng = np.random.default_rng(5)
    for b in robust.inside:
        y, e, ed = _samples(b, *ERROR, 6, rng)
        bad = _float_violations(LOITER, y, e, ed)
        assert not bad.any(), f"robust INSIDE box {b.tolist()}: sample y={y[bad][0]} e={e[bad][0]} ed={ed[bad][0]}"


def test_nominal_inside_boxes_can_be_unsafe_under_the_error(pavings):
    """Not vacuous: nominal INSIDE boxes exist that some error makes unsafe; none of them is robust INSIDE."""
    nominal, robust, _ = pavings
    rng = np.random.default_rng(6)
    unsafe = []
    for b in nominal.inside:
        y, e, ed = _samples(b, *ERROR, 4, rng)
        if _float_violations(LOITER, y, e, ed).any():
            unsafe.append(b)
    assert len(unsafe) >= 5
    v = classify_boxes(LOITER, ROBOT, CONSTRAINTS, np.array(unsafe), error=ERROR)
    assert not (v == Verdict.INSIDE).any()


def test_robust_verdicts_are_never_better_than_nominal(pavings):
    nominal, robust, _ = pavings
    rng = np.random.default_rng(7)
    boxes = np.concatenate([nominal.inside, nominal.undecided, nominal.outside[:2000],
                            _boxes(rng, 2000, 3.0, 17.0, 0.05, 1.5)])
    vn = classify_boxes(LOITER, ROBOT, CONSTRAINTS, boxes)
    for err in ((0.0, 0.0), (0.05, 0.07), ERROR, (1.0, 1.4)):
        ve = classify_boxes(LOITER, ROBOT, CONSTRAINTS, boxes, error=err)
        assert np.all(ve <= vn), err
        assert np.all(ve[vn == Verdict.OUTSIDE] == Verdict.OUTSIDE)
    # the raw error-box verdicts (no nominal minimum) are not better than nominal either
    y1, y2 = _intervals(boxes)
    enc = BoxEnclosure(LOITER, ROBOT, y1, y2, error=ERROR)
    raw = np.min([c.verdict(enc) for c in CONSTRAINTS], axis=0)
    raw = np.where((raw == Verdict.INSIDE) & ~enc.defined, Verdict.UNDECIDED, raw)
    assert not np.any((raw == Verdict.INSIDE) & (vn != Verdict.INSIDE))
    # a bigger error proves less: INSIDE area shrinks along the error bounds
    areas = [classify_area(boxes, err) for err in ((0.0, 0.0), (0.05, 0.07), ERROR, (1.0, 1.4))]
    assert areas[0] >= areas[1] >= areas[2] >= areas[3] and areas[3] < areas[0]


def classify_area(boxes, err):
    v = classify_boxes(LOITER, ROBOT, CONSTRAINTS, boxes, error=err)
    sel = boxes[v == Verdict.INSIDE]
    return float(np.prod(sel[:, :, 1] - sel[:, :, 0], axis=1).sum())


def test_paving_records_the_error(pavings, tmp_path):
    nominal, robust, _ = pavings
    assert "error" not in nominal.manifest()              # a nominal manifest is as before the key existed
    assert robust.manifest()["error"] == list(ERROR)
    path = robust.save(tmp_path / "robust.npz")
    back = Paving.load(path)
    assert back.error == ERROR
    assert np.array_equal(back.inside, robust.inside)
    assert Paving.load(nominal.save(tmp_path / "nominal.npz")).error is None
    # a manifest with a bad error value is refused, naming the key
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    man = json.loads(bytes(arrays["manifest"]).decode())
    man["error"] = [-1.0, 0.0]
    arrays["manifest"] = np.frombuffer(json.dumps(man).encode(), dtype=np.uint8)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match="'error'"):
        Paving.load(tmp_path / "bad.npz")


# ------------------------------------------------------------------ bad values
BAD = [-0.1, (-0.1, 0.0), (0.1, -1e-9), (float("nan"), 0.1), (0.1, float("inf")), (True, 0.1), (0.1, False),
       (0.1,), (0.1, 0.2, 0.3), 0.1, "0.1,0.2", ("0.1", 0.2), ((0.1, 0.1), 0.2), {"e": 0.1}, (1e7, 0.0),
       np.array(0.1)]


@pytest.mark.parametrize("bad", BAD, ids=[repr(b) for b in BAD])
def test_bad_error_values_are_refused_naming_error(bad):
    y1, y2 = _intervals(np.array([[[5.0, 5.1], [5.0, 5.1]]]))
    with pytest.raises(ValueError, match="parameter 'error'"):
        BoxEnclosure(LOITER, ROBOT, y1, y2, error=bad)
    with pytest.raises(ValueError, match="classify_boxes: parameter 'error'"):
        classify_boxes(LOITER, ROBOT, CONSTRAINTS, np.array([[[5.0, 5.1], [5.0, 5.1]]]), error=bad)
    with pytest.raises(ValueError, match="follow_set: parameter 'error'"):
        follow_set(LOITER, ROBOT, CONSTRAINTS, box=REGION, eps=1.0, error=bad)


def test_good_error_values():
    assert check_error(None) is None
    assert check_error((0, 0)) == (0.0, 0.0)
    assert check_error([0.1, np.float32(0.5)]) == (0.1, float(np.float32(0.5)))
    assert check_error(np.array([0.2, 0.28])) == (0.2, 0.28)


@pytest.mark.parametrize("field", [PAPER_FIELD, LOITER], ids=["vanderpol", "loiter"])
def test_boxes_where_the_velocity_may_vanish_are_never_inside(field):
    """Around Ψ = 0 (the equilibrium), and where |e| may cancel Ψ: never INSIDE, no NaN, no warning
    (pytest turns followset's RuntimeWarnings into errors)."""
    rng = np.random.default_rng(3)
    centre = np.asarray(getattr(field, "center", (0.0, 0.0)))
    boxes = _boxes(rng, 300, -1.5, 1.5, 0.01, 3.0) + centre[None, :, None]
    boxes = np.concatenate([boxes, np.array([[[-1e6, 1e6], [-1e6, 1e6]]])])     # huge enclosures
    y1, y2 = _intervals(boxes)
    err = (2.0, 1.0)                                  # > |Ψ| near the centre: ẏ = 0 is reachable
    enc = BoxEnclosure(field, ROBOT, y1, y2, error=err)
    det, n2 = enc.curvature_terms
    g = enc.hitch_poly(ia.Interval(TAN70_SQ))
    for iv in (det, n2, enc.tan_hitch, g, *enc.heading, *enc.tank_heading):
        assert not np.isnan(iv.lo).any() and not np.isnan(iv.hi).any()
        assert np.all(iv.lo <= iv.hi)
    # |ẏ|² = |Ψ + e|² reaches 0 wherever |Ψ| <= e_max on the box: then not defined
    psi_small = np.hypot(*field(boxes.mean(axis=2)).T) < err[0]
    assert psi_small.sum() > 50
    assert not enc.defined[psi_small].any()
    v = classify_boxes(field, ROBOT, [HitchAngle(70.0)], boxes, error=err)
    assert not (v[psi_small | ~enc.defined] == Verdict.INSIDE).any()


def _bits(x):
    """A nested structure of Intervals / arrays as a flat list of arrays (for bit-for-bit comparison)."""
    if isinstance(x, ia.Interval):
        return [np.asarray(x.lo), np.asarray(x.hi)]
    if isinstance(x, dict):
        return [a for k in sorted(x, key=str) for a in _bits(x[k])]
    if isinstance(x, (tuple, list)):
        return [a for v in x for a in _bits(v)]
    return [np.asarray(x)]


@pytest.mark.parametrize("field", [PAPER_FIELD, LOITER], ids=["vdp", "loiter"])
def test_restricted_enclosure_reuses_the_error_free_values_bit_for_bit(field):
    """BoxEnclosure.restricted(rows, error): once the nominal enclosure computed Ψ, the curvature terms and the
    actuator envelope's quantities, the restricted one holds them at those rows, and every quantity the
    constraints read (and each constraint's verdict) is bit for bit a fresh robust enclosure's over the same
    boxes; the error-dependent ones are not copied."""
    from followset.constraints import ActuatorEnvelope
    from followset.fields import ConstantSpeed
    rng = np.random.default_rng(11)
    f = ConstantSpeed(base=field, speed=1.0)
    boxes = _boxes(rng, 300, -25.0, 25.0, 0.01, 1.5)
    y1, y2 = _intervals(boxes)
    err = (0.03, 0.05)
    act = ActuatorEnvelope(speed=1.0, error_radius=0.03)
    cons = [HitchAngle(70.0), Obstacles([PAPER_OBSTACLE]), Workspace(PAPER_WORKSPACE), act]
    nominal = BoxEnclosure(f, ROBOT, y1, y2)
    for c in cons:
        c.verdict(nominal)
    assert "psi" in nominal.__dict__ and nominal.error_free
    rows = np.sort(rng.choice(len(boxes), 170, replace=False))
    got = nominal.restricted(rows, error=err)
    assert got.error == err and "psi" in got.__dict__ and "curvature_terms" not in got.__dict__
    fresh = BoxEnclosure(f, ROBOT, y1[rows], y2[rows], error=err)
    for c in cons:
        a, b = c.verdict(got), c.verdict(fresh)
        assert np.array_equal(a, b), type(c).__name__
    for name in ("psi", "curvature_terms", "heading", "tan_hitch", "tank_heading", "defined", "acceleration"):
        for a, b in zip(_bits(getattr(got, name)), _bits(getattr(fresh, name))):
            assert np.array_equal(a, b, equal_nan=True), name
    for a, b in zip(_bits([(p.c1, p.c2, p.a1, p.a2) for p in got.parts()]),
                    _bits([(p.c1, p.c2, p.a1, p.a2) for p in fresh.parts()])):
        assert np.array_equal(a, b, equal_nan=True)
    for a, b in zip(_bits(act.quantities(got)), _bits(act.quantities(fresh))):
        assert np.array_equal(a, b, equal_nan=True)
