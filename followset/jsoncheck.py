"""Strict checks of values read from untrusted JSON (maps, certificate manifests).

JSON is loose where numbers matter: ``true`` is an ``int`` in Python, ``"1"``
compares with nothing, ``1e400`` parses to ``inf``, a list can nest a thousand
levels deep and an integer can have 4000 digits. The readers of
:mod:`followset.mapspec`, :mod:`followset.robot` and
:func:`followset.constraints.constraint_from_dict` call these helpers, so every
number is a real (not a bool, not a string), finite and bounded, every list has
a bounded length, and every error is a ``ValueError`` whose message starts with
the path of the offending value (``workspace[0][1]: expected a number, got
True``). The callers prefix their source (``map 'm.json': ...``).

Bounds (module constants, documented in :mod:`followset.mapspec`):

* :data:`MAX_COORD` = 1e6 m: every coordinate, length and radius;
* :data:`MAX_POLYGON_VERTICES`, :data:`MAX_TOTAL_VERTICES`, :data:`MAX_POLYGONS`:
  the polygon checks are exact (rational arithmetic, O(n²) per polygon), so the
  counts bound both memory and the validation time;
* :data:`MAX_DEPTH`: nesting of lists and objects.
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Iterable, Mapping

import numpy as np

__all__ = ["MAX_COORD", "MAX_POLYGON_VERTICES", "MAX_TOTAL_VERTICES", "MAX_POLYGONS", "MAX_DEPTH", "brief",
           "number", "numbers_array", "flag", "text", "bounded_list", "check_keys", "check_depth"]

MAX_COORD = 1e6             # [m] largest |coordinate|, length, radius
MAX_POLYGON_VERTICES = 64   # [-] vertices of one polygon
MAX_TOTAL_VERTICES = 1024   # [-] vertices of all polygons of one map / constraint
MAX_POLYGONS = 256          # [-] polygons (obstacles) of one map / constraint
MAX_DEPTH = 16              # [-] nesting of lists / objects (a valid map needs 5)


def brief(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: hostile values must not flood the messages."""
    try:
        r = repr(value)
    except Exception:  # noqa: BLE001 - a repr that fails is itself hostile; describe the type only
        return f"<{type(value).__name__}>"
    return r if len(r) <= limit else r[:limit - 5] + " ...>"


def _is_real(v) -> bool:
    # bool (and numpy's bool_) are ints for Python, never numbers in a map
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def number(v: Any, path: str, *, lo: float = -MAX_COORD, hi: float = MAX_COORD,
           lo_open: bool = False, hi_open: bool = False, unit: str = "") -> float:
    """``v`` as a float in [lo, hi] (open ends if ``lo_open`` / ``hi_open``); ValueError naming ``path``."""
    if not _is_real(v):
        raise ValueError(f"{path}: expected a number, got {brief(v)}")
    # compare before converting: float() of a 400-digit int overflows, the comparison does not
    ok_lo = v > lo if lo_open else v >= lo
    ok_hi = v < hi if hi_open else v <= hi
    if not (ok_lo and ok_hi):   # NaN fails both
        lb, rb = "(" if lo_open else "[", ")" if hi_open else "]"
        u = f" {unit}" if unit else ""
        raise ValueError(f"{path}: must be a number in {lb}{lo:g}, {hi:g}{rb}{u}, got {brief(v)}")
    f = float(v)
    if not math.isfinite(f):   # pragma: no cover - excluded by the finite bounds above
        raise ValueError(f"{path}: must be finite, got {brief(v)}")
    return f


def numbers_array(v: Any, shape: tuple[int, ...], path: str, *, bound: float = MAX_COORD) -> np.ndarray:
    """Nested lists of numbers of exactly ``shape``, each in [-bound, bound], as a float array.

    Errors name the first bad element, e.g. ``workspace[1][0]: expected a number, got True``.
    """
    out = np.empty(shape, dtype=float)

    def walk(x, depth: int, idx: tuple[int, ...], where: str):
        if depth == len(shape):
            out[idx] = number(x, where, lo=-bound, hi=bound)
            return
        if isinstance(x, np.ndarray):
            if x.dtype.kind not in "iuf":
                raise ValueError(f"{where}: expected numbers, got an array of {x.dtype}")
            x = x.tolist()
        if not isinstance(x, (list, tuple)):
            raise ValueError(f"{where}: expected numbers of shape {shape[depth:]}, got {brief(x)}")
        if len(x) != shape[depth]:
            raise ValueError(f"{where}: expected numbers of shape {shape[depth:]}, got {len(x)} entries: "
                             f"{brief(x)}")
        for i, e in enumerate(x):
            walk(e, depth + 1, idx + (i,), f"{where}[{i}]")

    walk(v, 0, (), path)
    return out


def flag(v: Any, path: str) -> bool:
    """``v`` as a bool: only ``true`` / ``false`` (not 0, 1, "no")."""
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{path}: expected true or false, got {brief(v)}")
    return bool(v)


def text(v: Any, path: str, max_len: int, *, non_empty: bool = False) -> str:
    """``v`` as a string of at most ``max_len`` characters."""
    if not isinstance(v, str):
        raise ValueError(f"{path}: expected a string, got {brief(v)}")
    if non_empty and not v:
        raise ValueError(f"{path}: must be a non-empty string")
    if len(v) > max_len:
        raise ValueError(f"{path}: at most {max_len} characters, got {len(v)}: {brief(v)}")
    return v


def bounded_list(v: Any, path: str, max_len: int, *, min_len: int = 0, what: str = "entries") -> list:
    """``v`` as a list (a JSON array) of ``min_len`` to ``max_len`` elements."""
    if isinstance(v, tuple):
        v = list(v)
    if not isinstance(v, list):
        raise ValueError(f"{path}: expected a list of {what}, got {type(v).__name__}: {brief(v)}")
    if not (min_len <= len(v) <= max_len):
        raise ValueError(f"{path}: expected {min_len} to {max_len} {what}, got {len(v)}")
    return v


def check_keys(d: Any, path: str, allowed: Iterable[str], required: Iterable[str] = ()) -> Mapping:
    """``d`` as a mapping whose keys are among ``allowed`` and include ``required``."""
    at = f"{path}: " if path else ""
    if not isinstance(d, Mapping):
        raise ValueError(f"{at}expected an object, got {type(d).__name__}: {brief(d)}")
    allowed = set(allowed)
    unknown = [k for k in d if not (isinstance(k, str) and k in allowed)]
    if unknown:
        shown = sorted(map(brief, unknown))
        more = f" (and {len(shown) - 10} more)" if len(shown) > 10 else ""
        raise ValueError(f"{at}unknown key(s) [{', '.join(shown[:10])}]{more}; known: {sorted(allowed)}")
    for k in required:
        if k not in d:
            raise ValueError(f"{path + '.' if path else ''}{k}: missing required field")
    return d


def check_depth(obj: Any, path: str, max_depth: int = MAX_DEPTH) -> None:
    """Refuse lists / objects nested deeper than ``max_depth`` (iterative: no recursion on hostile input)."""
    stack = [(obj, 1)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, Mapping):
            children: Iterable = x.values()
        elif isinstance(x, (list, tuple)):
            children = x
        else:
            continue
        if depth > max_depth:
            raise ValueError(f"{path + ': ' if path else ''}lists / objects nested deeper than {max_depth} levels")
        stack.extend((c, depth + 1) for c in children)
