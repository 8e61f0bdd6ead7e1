"""Bounded work: a box / time budget that the caller sets once and the engine honours everywhere.

A hostile or careless flag (``--eps 1e-6``, ``--t-end 1e300``, a workspace of
±1e20 m) must not run past any patience. Instead of passing limits through
every call, the caller opens a budget for a block of work::

    with work_budget(max_boxes=5_000_000, seconds=60):
        cert = certify(spec)          # follow_set, viable_set, the cycle tube: all bounded

and the engine's loops (SIVIA's worklist in :mod:`followset.sivia`, the
validated integrator's steps in :mod:`followset.validated`, the viable-set
enclosures and fixed point in :mod:`followset.viability`) call
:func:`check_time` / :func:`box_limit`. The budget lives in a
:class:`contextvars.ContextVar`, so it follows the calling thread or task and
nested budgets only ever tighten the outer one.

A budget that is reached raises :class:`BudgetExceeded` (a ``RuntimeError``)
naming which budget, where the work stood and how far it got. The
``followset`` CLI turns it into one line on stderr and exit code 6
(:data:`EXIT_BUDGET`).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import time
from typing import Iterator

__all__ = ["BudgetExceeded", "WorkBudget", "work_budget", "current_budget", "check_time", "box_limit",
           "check_boxes", "exceeded_boxes", "EXIT_BUDGET"]

#: exit code of the ``followset`` CLI when a work budget is reached
EXIT_BUDGET = 6


class BudgetExceeded(RuntimeError):
    """A work budget was reached; nothing was returned.

    Attributes: ``budget`` (``"max_boxes"`` or ``"time_limit"``), ``limit`` (its
    value), ``where`` (the computation, e.g. ``"follow_set"``) and ``progress``
    (a short human-readable account of how far the work got).
    """

    def __init__(self, message: str, *, budget: str, limit: float, where: str, progress: str = ""):
        super().__init__(message)
        self.budget = budget
        self.limit = limit
        self.where = where
        self.progress = progress


@dataclasses.dataclass(frozen=True)
class WorkBudget:
    """The budget in force: ``max_boxes`` (None: unlimited) and a ``deadline`` (``time.monotonic``)."""

    max_boxes: int | None = None
    seconds: float | None = None
    deadline: float | None = None

    def remaining_seconds(self) -> float | None:
        return None if self.deadline is None else self.deadline - time.monotonic()


_CURRENT: contextvars.ContextVar[WorkBudget | None] = contextvars.ContextVar("followset_work_budget",
                                                                             default=None)


def _check_max_boxes(max_boxes, who: str = "work_budget") -> int | None:
    if max_boxes is None:
        return None
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, (int, float)) or not math.isfinite(max_boxes) \
            or max_boxes < 1 or max_boxes != int(max_boxes):
        raise ValueError(f"{who}: parameter 'max_boxes' must be a whole number >= 1 or None, "
                         f"got {max_boxes!r}")
    return int(max_boxes)


def _check_seconds(seconds) -> float | None:
    if seconds is None:
        return None
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds) \
            or seconds <= 0:
        raise ValueError(f"work_budget: parameter 'seconds' must be a finite number > 0 or None, got {seconds!r}")
    return float(seconds)


@contextlib.contextmanager
def work_budget(max_boxes: int | None = None, seconds: float | None = None) -> Iterator[WorkBudget]:
    """Bound the work done inside the ``with`` block.

    ``max_boxes``: most boxes one SIVIA paving may evaluate (and most cells a
    viable set may hold); ``seconds``: wall-clock limit from entering the block.
    None leaves that budget as the enclosing one (or unlimited). Inside an
    enclosing budget the tighter of the two applies.
    """
    max_boxes = _check_max_boxes(max_boxes)
    seconds = _check_seconds(seconds)
    outer = _CURRENT.get()
    deadline = None if seconds is None else time.monotonic() + seconds
    if outer is not None:
        if outer.max_boxes is not None:
            max_boxes = outer.max_boxes if max_boxes is None else min(max_boxes, outer.max_boxes)
        if outer.deadline is not None and (deadline is None or outer.deadline < deadline):
            deadline, seconds = outer.deadline, outer.seconds
    budget = WorkBudget(max_boxes=max_boxes, seconds=seconds, deadline=deadline)
    token = _CURRENT.set(budget)
    try:
        yield budget
    finally:
        _CURRENT.reset(token)


def current_budget() -> WorkBudget | None:
    """The budget in force, or None outside any :func:`work_budget` block."""
    return _CURRENT.get()


def check_time(where: str, progress: str | None = None) -> None:
    """Raise :class:`BudgetExceeded` if the time budget has run out.

    Cheap (a context lookup and a clock read): meant for every iteration of an
    engine loop. ``progress`` is called out in the message (e.g. ``"t = 3.2 of
    100 s"``).
    """
    budget = _CURRENT.get()
    if budget is None or budget.deadline is None or time.monotonic() < budget.deadline:
        return
    done = f" after {progress}" if progress else ""
    raise BudgetExceeded(f"{where}: time limit of {budget.seconds:g} s reached{done}; "
                         f"raise the time limit (--time-limit) or ask for less work",
                         budget="time_limit", limit=budget.seconds, where=where, progress=progress or "")


def box_limit(max_boxes: int | None = None, who: str = "box_limit") -> tuple[int | None, str]:
    """The box limit in force: the tighter of ``max_boxes`` (a caller's argument) and the budget's.

    Returns ``(limit, name)``: ``name`` says where the limit comes from, for
    messages (``"max_boxes=…"`` or ``"the work budget's max_boxes=…"``).
    """
    max_boxes = _check_max_boxes(max_boxes, who)
    budget = _CURRENT.get()
    ctx = None if budget is None else budget.max_boxes
    if ctx is not None and (max_boxes is None or ctx < max_boxes):
        return ctx, f"the work budget's max_boxes={ctx} (--max-boxes)"
    if max_boxes is None:
        return None, "no box limit"
    return max_boxes, f"max_boxes={max_boxes}"


def check_boxes(count: int, where: str, progress: str) -> None:
    """Raise :class:`BudgetExceeded` if ``count`` boxes (or cells) exceed the budget's ``max_boxes``."""
    limit, source = box_limit(None)
    if limit is not None and count > limit:
        raise exceeded_boxes(where, limit, source, f"{count} boxes needed: {progress}")


def exceeded_boxes(where: str, limit: int, source: str, progress: str, hint: str = "") -> BudgetExceeded:
    """The :class:`BudgetExceeded` for a reached box limit (raised by the caller)."""
    return BudgetExceeded(f"{where}: box budget reached: {source}; {progress}" + (f"; {hint}" if hint else ""),
                          budget="max_boxes", limit=limit, where=where, progress=progress)
