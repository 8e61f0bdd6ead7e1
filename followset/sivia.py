"""SIVIA: the follow set bracketed between an inner and an outer paving.

A breadth-first worklist: each level evaluates the *whole frontier* in one
vectorized call (interval enclosure of γ, then every constraint), files INSIDE
and OUTSIDE boxes, keeps UNDECIDED boxes of width ≤ eps, and bisects the rest
along their widest side. The follow set 𝕐 = γ⁻¹(𝕏) satisfies

    ∪ INSIDE  ⊂  𝕐  ⊂  ∪ INSIDE ∪ UNDECIDED.

**Robust follow set** (``error=(e_max, ed_max)``, design S4 §3.4, assumption A6):
𝕐_E = {y : Φ(y, Ψ + e, JΨ·(Ψ + e) + ė) meets every constraint for all e ∈ [−e_max, e_max]²,
ė ∈ [−ed_max, ed_max]²}. A box is INSIDE when it is INSIDE both nominally (e = ė = 0)
and over the whole error box (:class:`~followset.enclosure.BoxEnclosure` with ``error``);
OUTSIDE when it is OUTSIDE nominally or over the whole error box (either way every y of it
has an admissible error, e = 0 or any, that violates a constraint). So 𝕐_E ⊂ 𝕐 and the
verdicts with an error are never better than without, box by box.
"""

from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from . import interval as ia
from .budget import box_limit, check_time, exceeded_boxes
from .constraints import Constraint, Verdict, check_box, combine
from .enclosure import check_error, enclose
from .fields import VectorField
from .paving import Paving
from .robot import TankTrailer

__all__ = ["follow_set", "classify_boxes", "bisect", "MAX_COORD", "MIN_REL_EPS"]

log = logging.getLogger(__name__)

#: largest |coordinate| of a search box [m]: beyond it box widths, areas and the
#: robot's interval geometry lose all meaning (and overflow near 1e154 / 1e308)
MAX_COORD = 1e12
#: eps below MIN_REL_EPS x (the box's scale) cannot be resolved: bisection would stall
#: at the float spacing of the coordinates (midpoint == an end) and never finish
MIN_REL_EPS = 2.0 ** -40
#: frontiers larger than this are classified in slices (bounded memory, time budget checked between)
CLASSIFY_CHUNK = 1 << 18


def _verdicts(enc, constraints, n: int) -> np.ndarray:
    v = combine(c.verdict(enc) for c in constraints)
    if v is None:
        v = np.full(n, Verdict.INSIDE, dtype=np.int8)
    # γ is undefined where Ψ = 0 (with an error: where ẏ may vanish): such a box is never
    # INSIDE (HitchAngle already requires it; this covers constraint sets without it)
    return np.where((v == Verdict.INSIDE) & ~enc.defined, Verdict.UNDECIDED, v).astype(np.int8)


def classify_boxes(field: VectorField, robot: TankTrailer, constraints: Sequence[Constraint],
                   boxes: np.ndarray, error=None) -> np.ndarray:
    """Verdict (int8, :class:`Verdict`) for each box of ``boxes`` (N, 2, 2).

    ``error``: None, or (e_max [m/s], ed_max [m/s²]) >= 0 for the robust follow set
    (module docstring): the nominal verdict, then, on the boxes it does not prove
    OUTSIDE, the minimum with the verdict over the error box. ValueError naming
    'error' for a bad value.
    """
    err = check_error(error, "classify_boxes")
    boxes = np.asarray(boxes, dtype=float)
    y1 = ia.Interval(boxes[:, 0, 0], boxes[:, 0, 1])
    y2 = ia.Interval(boxes[:, 1, 0], boxes[:, 1, 1])
    nominal = enclose(field, robot, y1, y2)
    v = _verdicts(nominal, constraints, len(boxes))
    if err is None:
        return v
    rows = np.nonzero(v != Verdict.OUTSIDE)[0]
    if rows.size:     # what the nominal pass computed of the boxes alone is reused (BoxEnclosure.restricted)
        enc = nominal.restricted(rows, error=err)
        v[rows] = np.minimum(v[rows], _verdicts(enc, constraints, rows.size))
    return v


def _validate(constraints, box, eps, robot, field):
    if not isinstance(field, VectorField):
        raise ValueError(f"follow_set: parameter 'field' must be a VectorField, got {type(field).__name__}")
    if not isinstance(robot, TankTrailer):
        raise ValueError(f"follow_set: parameter 'robot' must be a TankTrailer, got {type(robot).__name__}")
    try:
        eps_f = float(eps)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"follow_set: parameter 'eps' must be a number, got {eps!r}") from exc
    if not np.isfinite(eps_f) or eps_f <= 0:
        raise ValueError(f"follow_set: parameter 'eps' must be a finite number > 0, got {eps!r}")
    b = check_box(box, "follow_set: parameter 'box'")
    if np.any(np.abs(b) > MAX_COORD):
        raise ValueError(f"follow_set: parameter 'box' has a coordinate beyond ±{MAX_COORD:g} m, got {b.tolist()}")
    scale = float(max(np.max(np.abs(b)), np.max(b[:, 1] - b[:, 0])))
    if eps_f < MIN_REL_EPS * scale:
        raise ValueError(f"follow_set: parameter 'eps' must be >= {MIN_REL_EPS * scale:.3g} m (a finer eps is below "
                         f"the float resolution of a search box of scale {scale:.4g} m), got {eps!r}")
    constraints = list(constraints)
    for i, c in enumerate(constraints):
        if not isinstance(c, Constraint):
            raise ValueError(f"follow_set: constraints[{i}] is not a constraint "
                             f"(HitchAngle, Obstacles, Workspace), got {type(c).__name__}: {c!r}")
    return constraints, b, eps_f


def follow_set(field: VectorField, robot: TankTrailer | None = None,
               constraints: Sequence[Constraint] = (), box=((-30.0, 30.0), (-30.0, 30.0)),
               eps: float = 0.05, progress: bool | None = None, max_boxes: int = 20_000_000,
               error=None) -> Paving:
    """Inner/outer paving of the follow set of ``field`` under ``constraints``.

    Parameters
    ----------
    field : VectorField
        Desired dynamics Ψ of the trailer centre.
    robot : TankTrailer
        Robot geometry (default: the paper's robot, ℓ = 1).
    constraints : sequence of Constraint
        HitchAngle, Obstacles, Workspace (any number; an empty list keeps only
        the requirement that γ is defined, Ψ ≠ 0).
    box : ((lo, hi), (lo, hi))
        Search box in y [m].
    eps : float
        Boxes are bisected while their widest side exceeds ``eps`` [m].
    progress : bool or None
        tqdm progress bar over the boxes resolved (None: when the work is large).
    max_boxes : int or None
        Safety valve on the total number of boxes evaluated (None: only the
        :func:`followset.budget.work_budget` in force, if any; otherwise the
        tighter of the two applies).
    error : None or (e_max, ed_max)
        Tracking-error bound, e_max [m/s] on |e| = |ẏ − Ψ|, ed_max [m/s²] on
        |ė| = |ÿ − JΨ·ẏ| (each boxed per axis), both finite and >= 0: the robust
        follow set (module docstring). None: on the follow manifold. Recorded in the
        paving (``Paving.error``, manifest key ``error`` when not None).

    Raises
    ------
    ValueError
        A bad parameter (named in the message), including a box beyond
        ±:data:`MAX_COORD` or an eps below the box's float resolution.
    followset.budget.BudgetExceeded
        The box or time budget was reached; also raised up front when eps is so
        small that one side of the box alone needs more leaves than the budget.
    """
    robot = TankTrailer() if robot is None else robot
    constraints, b, eps = _validate(constraints, box, eps, robot, field)
    error = check_error(error, "follow_set")
    limit, source = box_limit(max_boxes, "follow_set")
    t0 = time.perf_counter()
    sides = b[:, 1] - b[:, 0]
    total_area = float(np.prod(sides))
    # logs, not area / eps**2: that overflows (eps = 1e308) or divides by zero (eps**2 underflows)
    log2_leaves = float(np.log2(sides).sum() - 2.0 * np.log2(eps))
    # unless the root box is decided at once, the set's boundary crosses it and SIVIA resolves that
    # crossing down to eps: ~ (widest side / eps) leaves is the floor of a typical paving (the paper map
    # evaluates ~40x more). A request whose floor alone exceeds the budget is hopeless: refuse it now.
    min_leaves = float(np.ceil(np.max(sides) / eps))
    if limit is not None and min_leaves > limit:
        raise exceeded_boxes("follow_set", limit, source,
                             f"refused before starting: eps={eps:g} resolves {min_leaves:.3g} boxes along one "
                             f"{float(np.max(sides)):.4g} m side of the search box alone "
                             f"(up to 2^{log2_leaves:.1f} leaves over its {total_area:.4g} m²)",
                             hint="raise eps or the box budget")
    frontier = b[None].copy()
    kept = {Verdict.INSIDE: [], Verdict.OUTSIDE: [], Verdict.UNDECIDED: []}
    evaluated = 0
    levels = 0
    resolved = 0.0
    bar = None
    est_levels = int(np.ceil(max(log2_leaves, 0.0))) + 1
    if progress or (progress is None and est_levels > 26):
        try:
            from tqdm.auto import tqdm
            bar = tqdm(total=round(total_area, 6), desc="SIVIA (area resolved)", unit="m²",
                       leave=False)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            bar = None

    def so_far() -> str:
        return (f"SIVIA level {levels}: {evaluated} boxes evaluated, {len(frontier)} in the frontier, "
                f"{100.0 * resolved / total_area:.1f}% of the {total_area:.4g} m² search box resolved")

    try:
        while len(frontier):
            levels += 1
            check_time("follow_set", so_far())
            if limit is not None and evaluated + len(frontier) > limit:
                raise exceeded_boxes("follow_set", limit, source, so_far(),
                                     hint=f"raise eps (now {eps:g}) or the box budget")
            evaluated += len(frontier)
            v = _classify_sliced(field, robot, constraints, frontier, so_far, error)
            widths = frontier[:, :, 1] - frontier[:, :, 0]
            small = widths.max(axis=1) <= eps
            done_area = 0.0
            for verdict in (Verdict.INSIDE, Verdict.OUTSIDE):
                sel = frontier[v == verdict]
                kept[verdict].append(sel)
                done_area += float(np.prod(sel[:, :, 1] - sel[:, :, 0], axis=1).sum())
            und = v == Verdict.UNDECIDED
            final = frontier[und & small]
            kept[Verdict.UNDECIDED].append(final)
            done_area += float(np.prod(final[:, :, 1] - final[:, :, 0], axis=1).sum())
            frontier = bisect(frontier[und & ~small])
            resolved += done_area
            if bar is not None:
                bar.update(done_area)
            log.debug("SIVIA level %d: %d boxes evaluated, %d to bisect", levels, int(v.size), len(frontier) // 2)
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    cat = {k: (np.concatenate(v) if v else np.zeros((0, 2, 2))) for k, v in kept.items()}
    paving = Paving(box=b, eps=eps, inside=cat[Verdict.INSIDE], undecided=cat[Verdict.UNDECIDED],
                    outside=cat[Verdict.OUTSIDE], field=field, robot=robot,
                    constraints=tuple(constraints),
                    stats={"boxes_evaluated": evaluated, "levels": levels, "seconds": seconds}, error=error)
    log.info("follow_set: %d INSIDE, %d UNDECIDED, %d OUTSIDE boxes in %.3f s (%d evaluated)",
             len(paving.inside), len(paving.undecided), len(paving.outside), seconds, evaluated)
    return paving


def _classify_sliced(field, robot, constraints, frontier: np.ndarray, so_far, error=None) -> np.ndarray:
    """:func:`classify_boxes` over a frontier, in slices of CLASSIFY_CHUNK boxes when it is large.

    Verdicts are per box, so slicing changes nothing but peak memory; the time
    budget is checked between slices, so a huge level cannot overrun it by much.
    """
    if len(frontier) <= CLASSIFY_CHUNK:
        return classify_boxes(field, robot, constraints, frontier, error)
    parts = []
    for start in range(0, len(frontier), CLASSIFY_CHUNK):
        if start:
            check_time("follow_set", f"{so_far()} ({start} of this level's boxes classified)")
        parts.append(classify_boxes(field, robot, constraints, frontier[start:start + CLASSIFY_CHUNK], error))
    return np.concatenate(parts)


def bisect(boxes: np.ndarray) -> np.ndarray:
    """SIVIA's bisection: split each box at the midpoint of its widest side (the first axis on a tie),
    (N, 2, 2) -> (2N, 2, 2): all left halves, then all right halves, in the input order."""
    if len(boxes) == 0:
        return boxes
    w = boxes[:, :, 1] - boxes[:, :, 0]
    axis = np.argmax(w, axis=1)
    rows = np.arange(len(boxes))
    mid = 0.5 * (boxes[rows, axis, 0] + boxes[rows, axis, 1])
    left = boxes.copy()
    right = boxes.copy()
    left[rows, axis, 1] = mid
    right[rows, axis, 0] = mid
    return np.concatenate([left, right])
