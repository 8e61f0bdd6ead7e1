"""SIVIA: the follow set bracketed between an inner and an outer paving.

A breadth-first worklist: each level evaluates the *whole frontier* in one
vectorized call (interval enclosure of γ, then every constraint), files INSIDE
and OUTSIDE boxes, keeps UNDECIDED boxes of width ≤ eps, and bisects the rest
along their widest side. The follow set 𝕐 = γ⁻¹(𝕏) satisfies

    ∪ INSIDE  ⊂  𝕐  ⊂  ∪ INSIDE ∪ UNDECIDED.
"""

from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from . import interval as ia
from .constraints import Constraint, Verdict, _check_box, combine
from .enclosure import enclose
from .fields import VectorField
from .paving import Paving
from .robot import TankTrailer

__all__ = ["follow_set", "classify_boxes"]

log = logging.getLogger(__name__)


def classify_boxes(field: VectorField, robot: TankTrailer, constraints: Sequence[Constraint],
                   boxes: np.ndarray) -> np.ndarray:
    """Verdict (int8, :class:`Verdict`) for each box of ``boxes`` (N, 2, 2)."""
    boxes = np.asarray(boxes, dtype=float)
    y1 = ia.Interval(boxes[:, 0, 0], boxes[:, 0, 1])
    y2 = ia.Interval(boxes[:, 1, 0], boxes[:, 1, 1])
    enc = enclose(field, robot, y1, y2)
    v = combine(c.verdict(enc) for c in constraints)
    if v is None:
        v = np.full(len(boxes), Verdict.INSIDE, dtype=np.int8)
    # γ is undefined where Ψ = 0: such a box is never INSIDE (HitchAngle already
    # requires it; this covers constraint sets without it)
    return np.where((v == Verdict.INSIDE) & ~enc.defined, Verdict.UNDECIDED, v).astype(np.int8)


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
    b = _check_box(box, "follow_set: parameter 'box'")
    constraints = list(constraints)
    for i, c in enumerate(constraints):
        if not isinstance(c, Constraint):
            raise ValueError(f"follow_set: constraints[{i}] is not a constraint "
                             f"(HitchAngle, Obstacles, Workspace), got {type(c).__name__}: {c!r}")
    return constraints, b, eps_f


def follow_set(field: VectorField, robot: TankTrailer | None = None,
               constraints: Sequence[Constraint] = (), box=((-30.0, 30.0), (-30.0, 30.0)),
               eps: float = 0.05, progress: bool | None = None, max_boxes: int = 20_000_000) -> Paving:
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
    max_boxes : int
        Safety valve on the total number of boxes evaluated.
    """
    robot = TankTrailer() if robot is None else robot
    constraints, b, eps = _validate(constraints, box, eps, robot, field)
    t0 = time.perf_counter()
    total_area = float(np.prod(b[:, 1] - b[:, 0]))
    frontier = b[None].copy()
    kept = {Verdict.INSIDE: [], Verdict.OUTSIDE: [], Verdict.UNDECIDED: []}
    evaluated = 0
    levels = 0
    bar = None
    est_levels = int(np.ceil(np.log2(max(total_area / eps**2, 1.0)))) + 1
    if progress or (progress is None and est_levels > 26):
        try:
            from tqdm.auto import tqdm
            bar = tqdm(total=round(total_area, 6), desc="SIVIA (area resolved)", unit="m²",
                       leave=False)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            bar = None
    while len(frontier):
        levels += 1
        evaluated += len(frontier)
        if evaluated > max_boxes:
            raise RuntimeError(f"follow_set: more than max_boxes={max_boxes} boxes; raise eps "
                               f"(now {eps}) or max_boxes")
        v = classify_boxes(field, robot, constraints, frontier)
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
        frontier = _bisect(frontier[und & ~small])
        if bar is not None:
            bar.update(done_area)
        log.debug("SIVIA level %d: %d boxes evaluated, %d to bisect", levels, int(v.size), len(frontier) // 2)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    cat = {k: (np.concatenate(v) if v else np.zeros((0, 2, 2))) for k, v in kept.items()}
    paving = Paving(box=b, eps=eps, inside=cat[Verdict.INSIDE], undecided=cat[Verdict.UNDECIDED],
                    outside=cat[Verdict.OUTSIDE], field=field, robot=robot,
                    constraints=tuple(constraints),
                    stats={"boxes_evaluated": evaluated, "levels": levels, "seconds": seconds})
    log.info("follow_set: %d INSIDE, %d UNDECIDED, %d OUTSIDE boxes in %.3f s (%d evaluated)",
             len(paving.inside), len(paving.undecided), len(paving.outside), seconds, evaluated)
    return paving


def _bisect(boxes: np.ndarray) -> np.ndarray:
    """Split each box at the midpoint of its widest side: (N, 2, 2) -> (2N, 2, 2)."""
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
