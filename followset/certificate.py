"""Per-map safety certificates: the follow set, its viable subset, the tail proof, a checked limit cycle.

A certificate for a map (:class:`followset.mapspec.MapSpec`) proves what the shield
(:mod:`trailer_env.shield`) needs about the backup: the tracking controller β making
the trailer centre y follow Ψ_v = v·Ψ/|Ψ| — the map's field Ψ at a constant trailer
speed v [m/s] (same streamlines), with the flat input held over each control period h
and clipped to the agent's actuator envelope (the map's ``envelope``, =
``trailer_env.config.ActionLimits``). Format 3 (``followset.certificate/3``) holds

* the speed v (the map's ``backup.speed``, or "auto": the largest 0.05 m/s step at which
  the steady inputs along the limit cycle fit the envelope minus the reserve) and the
  sampled-data tracking-error set (:class:`followset.error_set.SampledErrorSet`, S6; exact
  rationals): E = {ξᵀ(P⊗I₂)ξ ≤ c} at the sampling instants and a region E(c_i) ⊃ E
  between them, |e| ≤ e_max (the map's error radius), |ė| ≤ ed_max at every time, invariant
  while the held-input mismatch |D'| ≤ D_max;
* the robust follow set — a :class:`Paving` of γ for Ψ_v with every tracking error in
  E's bounding box (A6), under the map's constraints (obstacles, workspace, hitch bound)
  and :class:`~followset.constraints.ActuatorEnvelope` (the steady backup's speed, turn
  rate and flat inputs fit the envelope minus the reserve);
* R (``robust``): the INSIDE cells where, for every error in E, β lies in the interior
  of the agent's input set (A4: the envelope leaves it unchanged) and the enclosure D̄ of
  the held-input mismatch over a control period is ≤ D_max (A5: E stays invariant, S6; for a
  rotation-equivariant field also S6-R, from the cell's radii about the centre, the smaller bound);
* V ⊂ R (``viable``): cells from which every solution of ẏ = Ψ_v(y) + e, |e| ≤ e_max,
  stays in R forever (A7, :func:`followset.viability.viable_set` with a disturbance); while only
  A7 fails, R and V are tried again on cells :data:`TAIL_FINE` times finer, at most :data:`TAIL_REFINEMENTS`
  times (``viable.cell_size`` says which); a backup with ``prove_tail`` false skips the tail proof (V: the exact flow's);
* a validated check that Ψ's limit cycle lies in V (a validated tube of one
  period, every tube box covered by V's cells), or a clear failure saying which
  part of the cycle is not.

Together (the theorem in :mod:`trailer_env.shield`): a robot in V with ξ ∈ E, following
the backup, satisfies every constraint of the map for all time, with inputs the agent
could have applied. Format 1 and 2 files are refused with a message to re-certify.

File format: one ``.npz`` with the arrays (``inside``, ``undecided``, ``outside``,
``viable``, ``robust``; float64 (K, 2, 2) boxes [box, axis, (lo, hi)]) and a JSON manifest
stored as UTF-8 bytes (``manifest``): format, map content hash, robot, field,
constraints, box, eps, paving stats, viable-set parameters and counts, the
cycle check, ``envelope``, ``backup`` (the map's, the certified speed, Ψ_v), ``error_set``,
``tail`` (splits, counts, the largest ZOH bound kept, the disturbance), versions of followset and numpy, build time, a SHA-256 of the
arrays and one of the manifest. Saving is atomic (:mod:`followset.atomic`).

Reading a file (:meth:`Certificate.load`) never unpickles and never evaluates
anything from it; it does every *structural* check before the data is used:

* array headers are read first: dtype float64, shape (K, 2, 2), K <= :data:`MAX_BOXES`
  (nothing is allocated for a hostile shape); the manifest is <= 16 MiB of JSON,
  nested at most 16 deep;
* both hashes match (an altered file: exit code 4);
* the manifest has exactly the keys :func:`certify` writes, each of the right
  type and within bounds checked *before* any allocation: ``eps`` (workspace
  area / eps² <= :data:`MAX_GRID`²), ``viable.cell_size`` (>= eps, workspace side /
  cell_size <= :data:`MAX_GRID`), ``viable.order`` (an int in
  [:data:`MIN_ORDER`, :data:`MAX_ORDER`]), ``viable.dt`` and ``viable.horizon``
  (finite > 0, horizon <= :data:`MAX_HORIZON`, horizon/dt <= :data:`MAX_STEPS`),
  V cells × steps <= :data:`MAX_FLOW_WORK`, the INSIDE boxes split into cells
  <= :data:`MAX_SPLIT_CELLS`;
* every box is finite with lo <= hi (lo < hi for INSIDE boxes and V cells) and
  inside the search box; UNDECIDED boxes are no wider than eps; the three
  pavings' areas add up to the search box; the counts and the area of V in the
  manifest are those of the arrays;
* with a map: map hash, robot, field, constraints and search box are the map's
  (exit code 3). The paving then uses the *map's* field, robot and constraints.

:func:`verify_certificate` (and :func:`verify` for a file) then re-evaluates every
claim that needs computing (exit code 5 when one fails): V is not empty; every
INSIDE box is re-evaluated directly; the raster and the candidate-cell count are
recomputed from the INSIDE boxes; every V cell lies in the INSIDE cells; V's
invariance is recomputed (flow enclosures of every cell, tube ⊂ INSIDE, image ⊂ V);
the limit-cycle check is re-run and must give the file's claim. Informative
fields (versions, map name, build time, iteration count) are type-checked only.

Exit codes of ``followset verify``: 0 valid; 3 the certificate does not match
the map (map hash, robot, field, constraints or box); 4 the file was altered or is
malformed (hash mismatch, unreadable, a missing key or a value out of bounds);
5 re-evaluation failed (an INSIDE box, a V cell, the cycle claim or a count that
does not hold, or an empty V).

The shield never uses a certificate that was not verified: it obtains it through
:func:`followset.trust.trusted_certificate` (verification from scratch on first
use, then a local HMAC trust record; also the cache, :func:`cached_certificate`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from . import jsoncheck
from .atomic import atomic_write
from .constraints import Verdict
from .npzfile import NpyHeaderError, read_checked_member
from .paving import Paving, arrays_digest

__all__ = ["Certificate", "CertificateError", "certify", "verify", "verify_certificate", "cached_certificate",
           "default_cache_dir", "built_in_this_process", "check_cycle_in_viable", "cycle_tube", "CERT_FORMAT", "ARRAY_NAMES",
           "MAX_BOXES", "MAX_GRID", "MIN_ORDER", "MAX_ORDER", "MAX_HORIZON", "MAX_STEPS", "MAX_FLOW_WORK",
           "MAX_SPLIT_CELLS", "certified_cell_sizes", "split_cells_bound"]

log = logging.getLogger(__name__)

CERT_FORMAT = "followset.certificate/3"
#: formats that are refused with a message to re-certify (never misread)
OLD_FORMATS = {"followset.certificate/1": "it predates the actuator-envelope and tail proofs (issue #12)",
               "followset.certificate/2": "its tail proof used the continuous-time ZOH bound, replaced by the "
                                          "sampled-data error set (followset.error_set/2)"}
ARRAY_NAMES = ("inside", "undecided", "outside", "viable", "robust")

# Bounds on what a file may ask the verifier to do (checked before anything is allocated).
MAX_BOXES = 1_000_000          # boxes per array (64 B each); eps = 0.1 maps have ~5-15 k
MAX_GRID = 4096                # cells per axis: workspace side / cell_size, raster size, sqrt(area) / eps
MIN_ORDER = 2
MAX_ORDER = 5                  # Taylor order of V's enclosures: certify uses 4; the symbolic Lie derivatives of
                               # a polynomial field take 1 s to compile at order 4, 2.5 s at 5, 160 s at 8
MAX_HORIZON = 1e4              # [s] abstraction horizon (certify: period / 6, 22 s on paper)
MAX_STEPS = 1000               # Taylor steps per horizon (certify: 20)
MAX_FLOW_WORK = 2_000_000      # V cells × Taylor steps (paper: 10 k × 20 = 0.2 M; ~300 B of arrays each)
MAX_SPLIT_CELLS = 4_000_000    # INSIDE boxes split into cells of cell_size (upper bound, paper: ~11 k)
MAX_MANIFEST_BYTES = 1 << 24
MAX_TEXT = 256                 # characters of the informative strings (versions, map name)

_REQUIRED = ("format", "followset_version", "numpy_version", "map_name", "map_sha256", "robot", "field",
             "constraints", "box", "eps", "paving_stats", "viable", "cycle", "seconds", "envelope", "backup",
             "error_set", "tail")
_TAIL_KEYS = ("proved", "reason", "splits", "checked_cells", "robust_cells", "dropped_actuator", "dropped_zoh",
              "zoh_min", "zoh_sup", "D_max", "disturbance")
MAX_SPLITS = 4                 # bisections per error axis in the tail's per-cell proofs (cost 4^splits)
_HASHES = ("arrays_sha256", "manifest_sha256")
_VIABLE_KEYS = ("cell_size", "horizon", "dt", "order", "candidate_cells", "kept_cells", "iterations", "raster",
                "area", "time")


class CertificateError(ValueError):
    """A certificate that cannot be trusted; ``code`` is the CLI exit code (3, 4 or 5)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def _manifest_digest(man: dict) -> str:
    body = {k: v for k, v in man.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _canonical_json(man: dict) -> str:
    """The manifest's content as canonical JSON, without the hashes it claims about itself."""
    body = {k: v for k, v in man.items() if k not in _HASHES}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=True)


def cycle_tube(field):
    """(y0, validated tube of one period of Ψ's limit cycle from y0), or None when the field has no known cycle:
    the tube every certificate's V must cover (:func:`check_cycle_in_viable`)."""
    from .validated import TaylorIntegrator
    y0 = field.cycle_point()   # the one limit-cycle finder (followset.cycles)
    if y0 is None:
        return None
    return y0, TaylorIntegrator(field, order=8, dt=field.period / 130, tube_width=0.2).integrate(y0, field.period)


def check_cycle_in_viable(field, viable, robot=None, constraints=(), tube=None) -> dict:
    """Validated tube of one period of Ψ's limit cycle; every tube box must be covered by V.
    ``tube``: :func:`cycle_tube` of ``field`` when the caller has it (computed here otherwise)."""
    from .raster import Raster
    tube = cycle_tube(field) if tube is None else tube
    if tube is None:
        return {"checked": False, "reason": f"no known limit cycle for field type {type(field).__name__}"}
    y0, tube = tube
    cells = viable.cells
    if len(cells) == 0:
        return {"checked": True, "inside_V": False, "first_bad_time": 0.0, "reason": "V is empty"}
    raster = Raster.union(np.asarray(viable.box, float), cells)
    ok = raster.covered(tube.boxes[:, :, 0], tube.boxes[:, :, 1])
    out = {"checked": True, "inside_V": bool(ok.all()), "cycle_point": y0.tolist(), "period": field.period,
           "tube_boxes": int(len(tube.boxes)), "final_width": tube.final_width}
    if not ok.all():
        k = int(np.nonzero(~ok)[0][0])
        out["first_bad_time"] = float(tube.t[k])
        out["first_bad_box"] = tube.boxes[k].tolist()
        out["bad_fraction"] = float((~ok).mean())
    return out


# ------------------------------------------------------------------ structural checks
def _bad(where: str, what: str) -> CertificateError:
    return CertificateError(f"{where}: {what}", 4)


def _number(man_value: Any, where: str, key: str, **bounds) -> float:
    try:
        return jsoncheck.number(man_value, f"{where}: manifest key {key!r}", **bounds)
    except ValueError as exc:
        raise CertificateError(str(exc), 4) from None


def _integer(v: Any, where: str, key: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise _bad(where, f"manifest key {key!r} must be an integer in [{lo}, {hi}], got {jsoncheck.brief(v)}")
    return v


def _mapping(v: Any, where: str, key: str) -> dict:
    if not isinstance(v, dict):
        raise _bad(where, f"manifest key {key!r} must be an object, got {jsoncheck.brief(v)}")
    return v


def _check_keys(d: dict, where: str, prefix: str, required, optional=()) -> None:
    missing = [k for k in required if k not in d]
    if missing:
        raise _bad(where, f"manifest key {prefix + missing[0]!r} is missing"
                          + (f" (and {[prefix + k for k in missing[1:]]})" if len(missing) > 1 else ""))
    unknown = sorted(str(k) for k in d if k not in required and k not in optional)
    if unknown:
        raise _bad(where, f"unknown manifest key(s) {[prefix + k for k in unknown][:10]}")


def _check_manifest(man: Any, where: str, require_hashes: bool) -> None:
    """Keys, types and bounds of a manifest (nothing is allocated from it before this passes)."""
    if not isinstance(man, dict):
        raise _bad(where, f"the manifest must be a JSON object, got {type(man).__name__}")
    try:
        jsoncheck.check_depth(man, f"{where}: manifest")
    except ValueError as exc:
        raise CertificateError(str(exc), 4) from None
    _check_format(man, where)
    _check_keys(man, where, "", _REQUIRED + (_HASHES if require_hashes else ()), _HASHES)
    for k in ("followset_version", "numpy_version", "map_name"):
        if not isinstance(man[k], str) or len(man[k]) > MAX_TEXT:
            raise _bad(where, f"manifest key {k!r} must be a string of at most {MAX_TEXT} characters, "
                              f"got {jsoncheck.brief(man[k])}")
    for k in ("map_sha256",) + tuple(h for h in _HASHES if h in man):
        v = man[k]
        if not (isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)):
            raise _bad(where, f"manifest key {k!r} must be 64 lowercase hex digits, got {jsoncheck.brief(v)}")
    for k in ("robot", "field", "paving_stats", "cycle"):
        _mapping(man[k], where, k)
    for k in ("envelope", "backup", "error_set", "tail"):
        _mapping(man[k], where, k)
    bk = man["backup"]
    _check_keys(bk, where, "backup.", ("map", "speed", "field"))
    _mapping(bk["map"], where, "backup.map")
    _mapping(bk["field"], where, "backup.field")
    _number(bk["speed"], where, "backup.speed", lo=0.0, lo_open=True, hi=1e3)
    tail = man["tail"]
    _check_keys(tail, where, "tail.", _TAIL_KEYS)
    _integer(tail["splits"], where, "tail.splits", 0, MAX_SPLITS)
    if not isinstance(tail["proved"], bool):
        raise _bad(where, f"manifest key 'tail.proved' must be true or false, got {jsoncheck.brief(tail['proved'])}")
    if not isinstance(tail["reason"], str) or len(tail["reason"]) > 4 * MAX_TEXT:
        raise _bad(where, f"manifest key 'tail.reason' must be a string of at most {4 * MAX_TEXT} characters")
    for k in ("checked_cells", "robust_cells", "dropped_actuator", "dropped_zoh"):
        _integer(tail[k], where, f"tail.{k}", 0, 10 ** 12)
    for k in ("zoh_min", "zoh_sup"):
        if tail[k] is not None:
            _number(tail[k], where, f"tail.{k}", lo=0.0, hi=math.inf)
    _number(tail["D_max"], where, "tail.D_max", lo=0.0, hi=1e6)
    _number(tail["disturbance"], where, "tail.disturbance", lo=0.0, hi=1e3)
    if not isinstance(man["constraints"], list):
        raise _bad(where, f"manifest key 'constraints' must be a list, got {jsoncheck.brief(man['constraints'])}")
    try:
        box = jsoncheck.numbers_array(man["box"], (2, 2), f"{where}: manifest key 'box'")
    except ValueError as exc:
        raise CertificateError(str(exc), 4) from None
    side = box[:, 1] - box[:, 0]
    if not np.all(side > 0):
        raise _bad(where, f"manifest key 'box' must have lo < hi on both axes, got {box.tolist()}")
    eps = _number(man["eps"], where, "eps", lo=0.0, lo_open=True)
    if side[0] * side[1] / eps ** 2 > MAX_GRID ** 2:
        raise _bad(where, f"manifest key 'eps' = {eps!r} is too fine for the box {box.tolist()}: area / eps² "
                          f"= {side[0] * side[1] / eps ** 2:.3g} > {MAX_GRID ** 2}")
    _number(man["seconds"], where, "seconds", lo=0.0, hi=1e9)
    stats = man["paving_stats"]
    for k in ("boxes_evaluated", "levels"):
        if k in stats:
            _integer(stats[k], where, f"paving_stats.{k}", 0, 10 ** 12)
    cyc = man["cycle"]
    if not isinstance(cyc.get("checked"), bool):
        raise _bad(where, f"manifest key 'cycle.checked' must be true or false, got "
                          f"{jsoncheck.brief(cyc.get('checked'))}")
    if cyc["checked"] and not isinstance(cyc.get("inside_V"), bool):
        raise _bad(where, f"manifest key 'cycle.inside_V' must be true or false, got "
                          f"{jsoncheck.brief(cyc.get('inside_V'))}")
    vm = _mapping(man["viable"], where, "viable")
    _check_keys(vm, where, "viable.", _VIABLE_KEYS)
    cell = _number(vm["cell_size"], where, "viable.cell_size", lo=eps)
    if side.max() / cell > MAX_GRID:
        raise _bad(where, f"manifest key 'viable.cell_size' = {cell!r} is too fine: box side / cell_size = "
                          f"{side.max() / cell:.4g} > {MAX_GRID}")
    horizon = _number(vm["horizon"], where, "viable.horizon", lo=0.0, lo_open=True, hi=MAX_HORIZON)
    dt = _number(vm["dt"], where, "viable.dt", lo=0.0, lo_open=True, hi=MAX_HORIZON)
    if horizon / dt > MAX_STEPS:
        raise _bad(where, f"manifest keys 'viable.horizon' = {horizon!r} / 'viable.dt' = {dt!r} ask for "
                          f"{horizon / dt:.4g} Taylor steps, more than {MAX_STEPS}")
    _integer(vm["order"], where, "viable.order", MIN_ORDER, MAX_ORDER)
    if vm["time"] not in ("rescaled", "real"):
        raise _bad(where, f"manifest key 'viable.time' must be 'rescaled' or 'real', got {jsoncheck.brief(vm['time'])}")
    if vm["time"] == "real" and not tail["proved"]:
        raise _bad(where, "manifest key 'viable.time' = 'real' needs a proved tail (the undisturbed V is computed "
                          "in the field's own time)")
    raster = vm["raster"]
    if not (isinstance(raster, list) and len(raster) == 2):
        raise _bad(where, f"manifest key 'viable.raster' must be 2 integers, got {jsoncheck.brief(raster)}")
    for i, n in enumerate(raster):
        _integer(n, where, f"viable.raster[{i}]", 1, MAX_GRID)
    for k in ("candidate_cells", "kept_cells", "iterations"):
        _integer(vm[k], where, f"viable.{k}", 0, 10 ** 12)
    _number(vm["area"], where, "viable.area", lo=0.0, hi=float(side[0] * side[1]) * (1 + 1e-9))


def _check_array_shapes(arrays: dict, where: str) -> None:
    for k in ARRAY_NAMES:
        a = arrays.get(k)
        if not isinstance(a, np.ndarray):
            raise _bad(where, f"array {k!r} is missing or not an array ({type(a).__name__})")
        if a.dtype != np.float64 or a.ndim != 3 or a.shape[1:] != (2, 2):
            raise _bad(where, f"array {k!r} must be float64 (K, 2, 2), got {a.dtype} {a.shape}")
        if a.shape[0] > MAX_BOXES:
            raise _bad(where, f"array {k!r} has {a.shape[0]} boxes, more than {MAX_BOXES}")


def _check_format(man: dict, where: str) -> None:
    fmt = man.get("format")
    if fmt in OLD_FORMATS:
        raise _bad(where, f"certificate format {fmt!r} is no longer accepted: {OLD_FORMATS[fmt]}; re-certify the "
                          f"map (`followset certify MAP`, or delete the cached file: the shield rebuilds it)")
    if fmt != CERT_FORMAT:
        raise _bad(where, f"format {jsoncheck.brief(fmt)}, expected {CERT_FORMAT!r}")


def _areas(b: np.ndarray) -> float:
    return float(np.prod(b[:, :, 1] - b[:, :, 0], axis=1).sum()) if len(b) else 0.0


def _check_arrays(arrays: dict, man: dict, where: str) -> None:
    """Every box finite, ordered, inside the search box; counts and areas as the manifest says."""
    root = np.asarray(man["box"], float)
    for k in ARRAY_NAMES:
        a = arrays[k]
        lo, hi = a[:, :, 0], a[:, :, 1]
        strict = k in ("inside", "viable", "robust")
        problems = (("is not finite", ~np.isfinite(a).all(axis=(1, 2))),
                    ("has lo >= hi" if strict else "has lo > hi", (lo >= hi if strict else lo > hi).any(axis=1)),
                    (f"is not inside the search box {root.tolist()}",
                     ((lo < root[:, 0]) | (hi > root[:, 1])).any(axis=1)))
        for what, bad in problems:
            if bad.any():
                i = int(np.nonzero(bad)[0][0])
                raise _bad(where, f"{k}[{i}] = {a[i].tolist()} {what} ({int(bad.sum())} such box(es))")
    eps = float(man["eps"])
    und = arrays["undecided"]
    if len(und):
        w = (und[:, :, 1] - und[:, :, 0]).max(axis=1)
        if w.max() > eps * (1 + 1e-9):
            i = int(np.argmax(w))
            raise _bad(where, f"undecided[{i}] = {und[i].tolist()} is wider than eps = {eps} (the paving's "
                              f"precision claim)")
    total = sum(_areas(arrays[k]) for k in ("inside", "undecided", "outside"))
    root_area = float(np.prod(root[:, 1] - root[:, 0]))
    if abs(total - root_area) > 1e-9 * root_area:
        raise _bad(where, f"the INSIDE, UNDECIDED and OUTSIDE boxes cover {total!r} m², not the search box's "
                          f"{root_area!r} m² (boxes overlap or are missing)")
    n_boxes = sum(len(arrays[k]) for k in ("inside", "undecided", "outside"))
    if man["paving_stats"].get("boxes_evaluated", n_boxes) < n_boxes:
        raise _bad(where, f"manifest key 'paving_stats.boxes_evaluated' = {man['paving_stats']['boxes_evaluated']} "
                          f"is less than the {n_boxes} boxes in the file")
    if man["tail"]["robust_cells"] != len(arrays["robust"]):
        raise _bad(where, f"manifest key 'tail.robust_cells' = {man['tail']['robust_cells']} but the file has "
                          f"{len(arrays['robust'])} robust cells")
    vm = man["viable"]
    V = arrays["viable"]
    if vm["kept_cells"] != len(V):
        raise _bad(where, f"manifest key 'viable.kept_cells' = {vm['kept_cells']} but the file has {len(V)} "
                          f"viable cells")
    if vm["kept_cells"] > vm["candidate_cells"]:
        raise _bad(where, f"manifest key 'viable.kept_cells' = {vm['kept_cells']} exceeds "
                          f"'viable.candidate_cells' = {vm['candidate_cells']}")
    area = _areas(V)
    if abs(float(vm["area"]) - area) > 1e-9 * max(area, 1.0):
        raise _bad(where, f"manifest key 'viable.area' = {vm['area']!r} but the viable cells cover {area!r} m²")
    steps = _taylor_steps(vm["horizon"], vm["dt"])
    work = len(V) * steps
    cell = float(vm["cell_size"])
    n_split = split_cells_bound(arrays["inside"], cell)
    if work > MAX_FLOW_WORK:
        raise _bad(where, f"{len(V)} viable cells × {steps} Taylor steps exceed the verifier's budget of "
                          f"{MAX_FLOW_WORK}")
    if n_split > MAX_SPLIT_CELLS:
        raise _bad(where, f"the INSIDE boxes split into up to {n_split:.3g} cells of 'viable.cell_size' = "
                          f"{cell!r}, more than {MAX_SPLIT_CELLS}")


def _taylor_steps(horizon, dt) -> int:
    """Taylor steps per flow enclosure of a viable set (horizon / dt): V cells × this is checked against
    :data:`MAX_FLOW_WORK`."""
    return math.ceil(float(horizon) / float(dt) - 1e-9)


def split_cells_bound(inside: np.ndarray, cell_size) -> float:
    """An upper bound of the cells the boxes ``inside`` (K, 2, 2) split into at ``cell_size`` [m]: checked against
    :data:`MAX_SPLIT_CELLS` before anything is allocated."""
    cell = float(cell_size)
    return float(np.prod(np.maximum(1.0, 2.0 * (inside[:, :, 1] - inside[:, :, 0]) / cell), axis=1).sum()) \
        if len(inside) else 0.0


def _check_matches(man: dict, spec, where) -> None:
    problems = []
    if man["map_sha256"] != spec.certificate_hash():
        problems.append(f"map content hash {man['map_sha256'][:12]}… != {spec.certificate_hash()[:12]}… "
                        f"of map {spec.name!r}")
    if man["robot"] != spec.robot.to_dict():
        problems.append(f"robot {jsoncheck.brief(man['robot'])} != the map's {spec.robot.to_dict()}")
    if man["field"] != spec.field.to_dict():
        problems.append(f"field {jsoncheck.brief(man['field'])} != the map's {spec.field.to_dict()}")
    if man["envelope"] != spec.envelope.to_dict():
        problems.append(f"envelope {jsoncheck.brief(man['envelope'])} != the map's {spec.envelope.to_dict()} "
                        f"(the backup was proved for another actuator envelope)")
    if man["backup"]["map"] != spec.backup.to_dict():
        problems.append(f"backup {jsoncheck.brief(man['backup']['map'])} != the map's {spec.backup.to_dict()}")
    else:
        try:
            expected = tail_problem(spec, float(man["backup"]["speed"]))
        except ValueError as exc:
            problems.append(f"backup speed {man['backup']['speed']!r}: {exc}")
        else:
            if man["backup"]["field"] != expected["field"].to_dict():
                problems.append(f"backup field {jsoncheck.brief(man['backup']['field'])} != "
                                f"{expected['field'].to_dict()}")
            if man["constraints"] != [c.to_dict() for c in expected["constraints"]]:
                problems.append("constraints differ from the map's (with its actuator envelope)")
    if not np.array_equal(np.asarray(man["box"], float), np.asarray(spec.workspace, float)):
        problems.append(f"box {man['box']} != the map's workspace {[list(r) for r in spec.workspace]}")
    if problems:
        raise CertificateError(f"{where}: certificate does not match the map: " + "; ".join(problems), 3)


def box_array_check(where: str):
    """The header check ``check(name, shape, dtype)`` of a certificate's box arrays (for
    :func:`followset.npzfile.read_checked_member`): float64 (K, 2, 2) with K <= MAX_BOXES, else a code-4
    error naming ``where`` and the array, raised before any of its data is read. Used by certificate and
    family files alike."""
    def check(k, shape, dtype):
        if dtype != np.float64 or len(shape) != 3 or shape[1:] != (2, 2) or shape[0] > MAX_BOXES:
            raise _bad(where, f"array {k!r} must be float64 (K, 2, 2) with K <= {MAX_BOXES}, got {dtype} {shape}")
    return check


def _read_npz(path: Path) -> tuple[Any, dict[str, np.ndarray]]:
    """(manifest, arrays) of a certificate file; array headers are checked before any data is read."""
    names = ("manifest",) + ARRAY_NAMES
    with zipfile.ZipFile(path) as zf:
        members = set(zf.namelist())
        missing = [k for k in names if f"{k}.npy" not in members]

        boxes = box_array_check(str(path))

        def check_header(k, shape, dtype):
            if k == "manifest":
                if dtype != np.uint8 or len(shape) != 1 or shape[0] > MAX_MANIFEST_BYTES:
                    raise _bad(str(path), f"the manifest must be at most {MAX_MANIFEST_BYTES} uint8 bytes, "
                                          f"got {dtype} {shape}")
            else:
                boxes(k, shape, dtype)

        try:
            if missing and "manifest" not in missing:
                # an older format first says so (re-certify), rather than "missing arrays"
                man = json.loads(bytes(read_checked_member(zf, "manifest", check_header)).decode("utf-8"))
                if isinstance(man, dict):
                    _check_format(man, str(path))
            if missing:
                raise _bad(str(path), f"not a certificate, missing {missing}")
            out = {k: read_checked_member(zf, k, check_header) for k in names}
        except NpyHeaderError as exc:
            raise _bad(str(path), str(exc)) from None
    man = json.loads(bytes(out.pop("manifest")).decode("utf-8"))
    return man, out


# ------------------------------------------------------------------ the certificate
@dataclasses.dataclass
class Certificate:
    """A map's certificate: ``manifest`` (JSON-able dict), the ``paving`` and V's cells (K, 2, 2).

    Build with :func:`certify`, read with :meth:`load`; use one through
    :func:`followset.trust.trusted_certificate` (it is verified or trusted first).
    """

    manifest: dict
    paving: Paving
    viable_cells: np.ndarray
    robust_cells: np.ndarray          #: cells R of the tail proof (A4, A5 per cell; V ⊂ R)

    @property
    def map_hash(self) -> str:
        return self.manifest["map_sha256"]

    # -- what the shield's proof reads (format 2) -------------------------------------------
    @property
    def envelope(self):
        """The actuator envelope (:class:`followset.envelope.Envelope`) the backup was proved to fit."""
        from .envelope import Envelope
        return Envelope.from_dict(self.manifest["envelope"])

    @property
    def backup(self):
        """The map's :class:`followset.envelope.Backup` with the speed resolved to the certified v [m/s]."""
        from .envelope import Backup
        return dataclasses.replace(Backup.from_dict(self.manifest["backup"]["map"]),
                                   speed=float(self.manifest["backup"]["speed"]))

    @property
    def backup_speed(self) -> float:
        """[m/s] the constant trailer speed v of the certified backup Ψ_v."""
        return float(self.manifest["backup"]["speed"])

    @property
    def backup_field(self):
        """Ψ_v = v·Ψ/|Ψ| (:class:`followset.fields.ConstantSpeed`), the field the backup tracks."""
        from .fields import ConstantSpeed
        return ConstantSpeed(self.paving.field, self.backup_speed)

    @property
    def error_set(self):
        """The sampled-data tracking-error set (:class:`followset.error_set.SampledErrorSet`): E(c) at the
        sampling instants and its region between them, proved invariant on R when the tail is proved."""
        from .error_set import SampledErrorSet
        return SampledErrorSet.from_dict(self.manifest["error_set"])

    @property
    def viable(self):
        from .viability import ViableSet
        return ViableSet(self.viable_cells, self.paving.box, self.paving.field,
                         self.manifest["viable"]["horizon"], self.manifest["viable"])

    def arrays(self) -> dict[str, np.ndarray]:
        """The four box arrays as stored in the file (float64 (K, 2, 2))."""
        return {"inside": np.asarray(self.paving.inside, float),
                "undecided": np.asarray(self.paving.undecided, float),
                "outside": np.asarray(self.paving.outside, float),
                "viable": np.asarray(self.viable_cells, float),
                "robust": np.asarray(self.robust_cells, float)}

    def content_digest(self) -> str:
        """SHA-256 of what the certificate *is*: its arrays as they are now and its canonical manifest.

        Recomputed on every call (an object modified after loading gets another
        digest); the hashes the manifest claims about itself are not part of it.
        """
        try:
            man = _canonical_json(self.manifest)
        except (TypeError, ValueError) as exc:
            raise CertificateError(f"certificate of map {self.manifest.get('map_name')!r}: the manifest is not "
                                   f"JSON ({exc})", 4) from None
        h = hashlib.sha256(b"followset.certificate-content/1\n")
        h.update(arrays_digest(self.arrays()).encode())
        h.update(b"\n")
        h.update(man.encode())
        return h.hexdigest()

    def stored_content(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(manifest with its two hashes, arrays): what a file holds (:meth:`save`, family files)."""
        man = dict(self.manifest)
        arrays = self.arrays()
        man["arrays_sha256"] = arrays_digest(arrays)
        man["manifest_sha256"] = _manifest_digest(man)
        return man, arrays

    def save(self, path) -> Path:
        """Write the certificate to ``path`` (the name is kept) atomically; returns the path."""
        man, arrays = self.stored_content()
        blob = np.frombuffer(json.dumps(man, sort_keys=True).encode(), np.uint8)
        path = atomic_write(path, lambda fh: np.savez_compressed(fh, manifest=blob, **arrays))
        self.manifest = man
        return path

    @classmethod
    def from_content(cls, manifest: dict, arrays: dict[str, np.ndarray], map_spec=None,
                     where: str = "certificate", require_hashes: bool = True) -> "Certificate":
        """A certificate from a manifest and its arrays, after every structural check (module docstring).

        The hashes are checked when present (required with ``require_hashes``); with
        ``map_spec``, that the certificate is for that map (code 3), and the paving
        then carries the map's own field, robot and constraints. Errors are
        :class:`CertificateError` naming ``where``, the key and the bad value.
        """
        if not isinstance(manifest, dict):
            raise _bad(where, f"the manifest must be a JSON object, got {type(manifest).__name__}")
        _check_format(manifest, where)
        if require_hashes or "manifest_sha256" in manifest:
            try:
                ok = _manifest_digest(manifest) == manifest.get("manifest_sha256")
            except (TypeError, ValueError) as exc:
                raise _bad(where, f"the manifest is not JSON ({exc})") from None
            if not ok:
                raise _bad(where, "the manifest was altered (manifest_sha256 does not match)")
        _check_array_shapes(arrays, where)
        if (require_hashes or "arrays_sha256" in manifest) \
                and arrays_digest(arrays) != manifest.get("arrays_sha256"):
            raise _bad(where, "the arrays were altered (arrays_sha256 does not match the manifest)")
        _check_manifest(manifest, where, require_hashes)
        if map_spec is not None:                # a wrong map (code 3) before the boxes' own checks (4)
            _check_matches(manifest, map_spec, where)
        _check_arrays(arrays, manifest, where)
        box = np.asarray(manifest["box"], float)
        if map_spec is not None:
            tp = tail_problem(map_spec, float(manifest["backup"]["speed"]))
            field, robot, constraints = map_spec.field, map_spec.robot, tuple(tp["constraints"])
        else:
            from .constraints import constraint_from_dict
            from .fields import field_from_dict
            from .robot import TankTrailer
            try:
                field = field_from_dict(manifest["field"])
                robot = TankTrailer.from_dict(manifest["robot"])
                constraints = tuple(constraint_from_dict(c) for c in manifest["constraints"])
            except (ValueError, TypeError) as exc:
                raise _bad(where, f"manifest: {exc}") from None
        paving = Paving(box=box, eps=float(manifest["eps"]), inside=arrays["inside"],
                        undecided=arrays["undecided"], outside=arrays["outside"], field=field, robot=robot,
                        constraints=constraints, stats=manifest["paving_stats"])
        return cls(manifest, paving, arrays["viable"], arrays["robust"])

    def checked_copy(self, map_spec=None, where: str | None = None) -> "Certificate":
        """An independent, structurally checked copy (:meth:`from_content`) of this object as it is now."""
        where = where or f"certificate object of map {jsoncheck.brief(self.manifest.get('map_name'))}"
        try:
            man = json.loads(json.dumps(self.manifest, allow_nan=True))     # a deep copy that is JSON
        except (TypeError, ValueError, RecursionError) as exc:
            raise _bad(where, f"the manifest is not JSON ({exc})") from None
        try:
            arrays = {k: np.array(a, dtype=np.float64, copy=True) for k, a in self.arrays().items()}
        except (TypeError, ValueError) as exc:
            raise _bad(where, f"the boxes are not float arrays ({exc})") from None
        return Certificate.from_content(man, arrays, map_spec, where, require_hashes=False)

    @classmethod
    def load(cls, path, map_spec=None) -> "Certificate":
        """Read and check a certificate file; with ``map_spec``, also check it is for that map."""
        path = Path(path)
        try:
            man, arrays = _read_npz(path)
        except CertificateError:
            raise
        except (OSError, ValueError, UnicodeDecodeError, KeyError, EOFError, zlib.error, zipfile.BadZipFile,
                NotImplementedError, RuntimeError, RecursionError, OverflowError) as exc:
            # RuntimeError: an encrypted zip member; NotImplementedError: an unknown compression
            raise CertificateError(f"{path}: unreadable certificate ({type(exc).__name__}: {exc})", 4) from None
        return cls.from_content(man, arrays, map_spec, str(path))


#: content digests of the certificates :func:`certify` built in this process (trusted: we computed them)
_BUILT_HERE: set[str] = set()


def built_in_this_process(cert: Certificate) -> bool:
    """True if ``cert``, as it is now (digest recomputed), was built by :func:`certify` in this process."""
    return cert.content_digest() in _BUILT_HERE


def register_built(cert: Certificate) -> None:
    """Count ``cert`` (as it is now) as built here: for certificates that :func:`certify` computed in a worker
    this process started (:func:`followset.parallel.run_tasks`; a Ray cluster the user gave the address of),
    returned as data and re-checked with :meth:`Certificate.from_content`. Never for a file read from disk."""
    _BUILT_HERE.add(cert.content_digest())


def malformed(where: str, what: str) -> CertificateError:
    """The error (code 4) for a malformed or altered certificate file: ``"<where>: <what>"``."""
    return _bad(where, what)


#: bisections per error axis of the tail's per-cell proofs (A4 actuator feasibility, A5 ZOH bound)
TAIL_SPLITS = 2
#: pieces per y axis of each cell in the ZOH proof (the inflated cell cut into TAIL_Y_SPLITS² boxes), and the
#: refinement of the cells that fail (:func:`followset.error_set.sampled_zoh_bound`'s ``refine``)
TAIL_Y_SPLITS = 2
TAIL_REFINE = (2, 2)
#: the per-cell proofs run cheapest first: a cell is checked at the next level (error splits, y splits, refine)
#: only while the previous ones did not prove it. Every level's verdict is a proof on its own (A4: the cell's β
#: range fits; A5: D̄ is an upper bound of sup|D'|), so a cell passes if one level proves it, and its D̄ is the
#: smallest bound found. The last level is the full one: the cascade proves every cell it alone proves (but those
#: TAIL_HOPELESS skips), and most cells pass at the first level for ~1/10 of its time (a sample of 2000 cells of
#: paper's wide: 78 % pass there; the cascade takes 2.0 s where the full level alone takes 2.85 s, measured)
TAIL_LEVELS = ((1, 1, ()), (TAIL_SPLITS, TAIL_Y_SPLITS, TAIL_REFINE))
#: while only A7 fails (every per-cell check of the cycle's cells passed), the tail proof is tried again on cells
#: this many times finer: the robust viable set of a small loiter needs them (harbor's 6 m `berth-north`,
#: measured: its robust V at |e| <= 0.01 m/s, v = 0.8 m/s is empty at 0.5 m cells, 482 m² holding the cycle at 0.25 m:
#: a 0.5 m cell spans 0.7 m of radius on a 6 m circle, so the images of the cells next to the cycle meet the dropped
#: cells). The certificate records the cell size its V has (``viable.cell_size``)
TAIL_FINE = 2
#: how many times the tail proof refines its cells by TAIL_FINE while only A7 fails (0.5 m cells: 0.25 m, then
#: 0.125 m). The second level is what a 5 m loiter needs: harbor's outer-basin-north clockwise at 0.8 m/s,
#: |e| <= 0.01 m/s has an empty robust V at 0.5 and 0.25 m cells and 222 m² holding the cycle at 0.125 m
#: (measured 2026-12-24, /work/scratch/s15/member_try.py); each level is bounded by MAX_SPLIT_CELLS and
#: MAX_FLOW_WORK like the first
TAIL_REFINEMENTS = 2
#: the levels (error splits, y splits) of the A4 proof per cell, cheapest first, the same rule: a cell goes to the
#: next level only while the previous ones did not prove it, and passes if one does (each level's verdict is a
#: proof on its own: every piece of the cell × E fits). A4's looseness is the dependency of β on ξ and y, not a
#: lack of authority: on paper's Van der Pol (v = 1 m/s, |e| ≤ 0.1 m/s) the cells of the limit cycle that fail
#: are 252/252 at (1, 1), 51 at (2, 1) (the former cascade's last level), 26 at (2, 2) and 0 at (4, 4); harbor's
#: members all pass at (2, 2) (measured; the finer levels run on those few cells only: +0.1 s there)
ACTUATOR_LEVELS = ((1, 1), (TAIL_SPLITS, 1), (TAIL_SPLITS, TAIL_Y_SPLITS), (2 * TAIL_SPLITS, 2 * TAIL_Y_SPLITS))
#: the levels certify tries on the cells off the limit cycle (the cycle's cells, which decide whether the proof can
#: close, get all of ACTUATOR_LEVELS): the finer ones proved A4 on 592 more cells of paper's wide and 973 of
#: islands:3, every one of which then failed the ZOH bound (R unchanged), for +1 s of certify and more on the members
#: whose tail does not close. A cell left out of R never costs safety; verify re-proves R's cells with every level
BULK_ACTUATOR_LEVELS = ACTUATOR_LEVELS[:2]
#: a cell whose first-level ZOH bound exceeds D_max more than this factor is not tried at the later levels: their
#: finer pieces never brought such a cell under D_max (measured on samples of 3000 cells of paper's wide and
#: harbor's outer-basin-north-cw: of 407 such cells none passed, while 3 of 29 with a factor in [8, 12) did), and
#: they cost most of the tail proof (each goes through every refinement). It bounds work only: a cell skipped is
#: left out of R, which never costs safety (R's cells are each proved; verify re-proves them the same way)
TAIL_HOPELESS = 12.0
#: cells probed first when the field has no known limit cycle (the tail proof stops if none passes)
PROBE_CELLS = 256
#: cells per chunk of the last ZOH level when one failure decides (the limit cycle's cells, which must all pass:
#: :func:`tail_cell_checks`'s ``stop_at_failure``). Paper's Van der Pol: 51 of its 462 cycle cells are beyond
#: TAIL_HOPELESS after the first level, which decides at once; refining the other 411 cost 1.44 s of its 5.8 s
#: certify before (3.5 s now; measured)
TAIL_STOP_CHUNK = 32


def resolve_backup_speed(map_spec) -> float:
    """[m/s] the constant trailer speed v of the map's backup: the map's ``backup.speed``, or for "auto" the
    largest speed on a 0.05 m/s grid at which the steady inputs along the limit cycle fit the envelope minus the
    reserve (:func:`followset.envelope.pick_speed`; a float pre-check only: the certificate then proves it).
    Raises :class:`followset.envelope.EnvelopeError` (a ValueError) naming the bound that fails."""
    from .envelope import check_speed, pick_speed, speed_grid
    env, bk = map_spec.envelope, map_spec.backup
    if map_spec.field.cycle_point() is None:
        # no known limit cycle to pre-check on: "auto" is the fastest grid speed strictly inside the speed
        # band; the certificate's ActuatorEnvelope constraint then proves (or drops) every box itself
        if bk.speed != "auto":
            return float(bk.speed)
        grid = speed_grid(env)
        band = grid[(grid > env.min_speed + bk.error_radius)
                    & (grid < (1 - bk.reserve) * env.max_speed - bk.error_radius)]
        if len(band) == 0:
            raise ValueError(f"the speed band [{env.min_speed + bk.error_radius:.4g}, "
                             f"{(1 - bk.reserve) * env.max_speed - bk.error_radius:.4g}] m/s (min_speed + "
                             f"error_radius, (1 - reserve)·max_speed - error_radius) holds no grid speed")
        return float(band.max())
    pts = map_spec.field.limit_cycle()
    if bk.speed == "auto":
        return float(pick_speed(map_spec.field, pts, env, bk.reserve, bk.error_radius))
    check_speed(map_spec.field, pts, env, float(bk.speed), bk.reserve, bk.error_radius)
    return float(bk.speed)


def tail_problem(map_spec, speed: float) -> dict:
    """What a certificate of ``map_spec`` proves for the backup at constant speed ``speed`` [m/s].

    ``field``: Ψ_v = v·Ψ/|Ψ| (:class:`~followset.fields.ConstantSpeed`, the streamlines of the map's field);
    ``constraints``: the map's constraints and :class:`~followset.constraints.ActuatorEnvelope` (the steady
    inputs fit the envelope minus the reserve); ``ellipsoid``, ``error_set``: the tracking-error set E
    (:mod:`followset.error_set`, for the envelope's gains and the map's error radius); ``envelope``,
    ``control_period``, ``speed``. Deterministic: certify and verify compute the same.
    """
    from .constraints import ActuatorEnvelope
    from .error_set import design_ellipsoid, sampled_error_set
    from .fields import ConstantSpeed
    env, bk = map_spec.envelope, map_spec.backup
    if isinstance(speed, bool) or not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"tail_problem: parameter 'speed' must be a finite number > 0, got {speed!r}")
    ell = design_ellipsoid(env.tracking_k1, env.tracking_k0)
    return {"field": ConstantSpeed(map_spec.field, speed),
            "constraints": list(map_spec.constraints)
            + [ActuatorEnvelope(env, speed, bk.reserve, bk.error_radius)],
            "ellipsoid": ell, "error_set": sampled_error_set(ell, bk.error_radius, bk.control_period), "envelope": env,
            "control_period": float(bk.control_period), "speed": float(speed)}


def _cell_intervals(cells: np.ndarray):
    """The y1, y2 Intervals of cells (K, 2, 2)."""
    from . import interval as ia
    return (ia.Interval(cells[:, 0, 0].copy(), cells[:, 0, 1].copy()),
            ia.Interval(cells[:, 1, 0].copy(), cells[:, 1, 1].copy()))


def _actuator_checks(tp: dict, cells: np.ndarray, levels: tuple = ACTUATOR_LEVELS) -> np.ndarray:
    """A4 per cell: β over the cell × the error region inside the interior of the agent's input set, proved at
    one of the ``levels`` (error splits, y splits; default :data:`ACTUATOR_LEVELS`), cheapest first."""
    from .error_set import actuator_feasible
    ok = np.zeros(len(cells), bool)
    for splits, y_splits in levels:
        todo = np.nonzero(~ok)[0]
        if len(todo) == 0:
            break
        y1, y2 = _cell_intervals(cells[todo])
        ok[todo] = np.asarray(actuator_feasible(tp["field"], y1, y2, tp["error_set"].region, tp["envelope"],
                                                splits, y_splits), bool)
    return ok


def tail_cell_checks(tp: dict, cells: np.ndarray, actuator=None, stop_at_failure: bool = False) -> dict:
    """Per cell (K, 2, 2): ``actuator`` (A4: β over the cell × the error region inside the interior of the agent's
    set) and ``zoh`` (D̄ [m/s³] ≥ sup|D'| over a held period from the cell, +inf where A4 fails; A5 by S6 of
    :mod:`followset.error_set`: E(c) is invariant at the samples, and the region between them, while
    D̄ ≤ D_max). For a field with a rotation centre, S6-R first (:func:`~followset.error_set.radial_zoh_bound`,
    from the cell's radii: the same radial pieces for every cell, so any set of cells gets the same verdicts);
    then the box levels of :data:`TAIL_LEVELS` on the cells where it does not apply (and, for other fields, on
    every cell), cheapest first (a cell beyond :data:`TAIL_HOPELESS` after the first stops there); each bound is
    valid, the smallest is kept; a cell left above D_max is out of R, which never costs safety.
    ``actuator``: the A4 verdicts of these cells when already computed. ``stop_at_failure`` (for a set of cells
    that must all pass, the limit cycle's): a cell failing A4, or left above D_max after every level (or
    hopeless after the first), already decides that the set does not; the last level then runs on the cells
    in chunks of :data:`TAIL_STOP_CHUNK`, worst first, until one stays above D_max, and the cells not refined
    keep their earlier (valid) bounds. ``unrefined`` counts them (0 without ``stop_at_failure``)."""
    from .error_set import cell_radii, radial_zoh_bound, sampled_zoh_bound
    if len(cells) == 0:
        return {"actuator": np.zeros(0, bool), "zoh": np.zeros(0), "unrefined": 0}
    err, env = tp["error_set"], tp["envelope"]
    act = _actuator_checks(tp, cells) if actuator is None else np.asarray(actuator, bool)
    D = np.full(len(cells), np.inf)        # a cell failing A4 is out of R whatever its ZOH bound: not computed
    D_max = float(err.D_max)
    center = tp["field"].rotation_center()
    boxed = act.copy()                     # the cells the box levels may try
    if center is not None and act.any():   # S6-R first: a cell's bound from its range of radii alone
        on = np.nonzero(act)[0]
        y1, y2 = _cell_intervals(cells[on])
        D[on] = radial_zoh_bound(tp["field"], *cell_radii(center, y1, y2), err, env, TAIL_SPLITS)
        # the box levels only where S6-R does not apply (its band reaches the centre): where it gives a finite
        # bound above D_max they almost never prove the cell (paper's 9 m loiter: 2 of 411, for 1.4 s)
        boxed &= ~np.isfinite(D)
    unrefined = 0
    # a cell failing A4, or S6-R's bound (final where the box levels do not run) above D_max: decided already
    decided = stop_at_failure and bool((~act | (~boxed & ~(D <= D_max))).any())

    def level(idx, splits, y_splits, refine):
        y1, y2 = _cell_intervals(cells[idx])
        D[idx] = np.minimum(D[idx], np.asarray(sampled_zoh_bound(tp["field"], y1, y2, err, env, splits, y_splits,
                                                                 refine=refine), float))
    for k, (splits, y_splits, refine) in enumerate(TAIL_LEVELS):
        hopeless = (D > TAIL_HOPELESS * D_max) if k > 0 else np.zeros(len(D), bool)
        todo = np.nonzero(boxed & ~(D <= D_max) & ~hopeless)[0]
        decided = decided or (stop_at_failure and bool((boxed & hopeless).any()))
        if len(todo) == 0:
            break
        if decided:
            unrefined = len(todo)
            break
        if not (stop_at_failure and k == len(TAIL_LEVELS) - 1):
            level(todo, splits, y_splits, refine)
            continue
        todo = todo[np.argsort(-D[todo], kind="stable")]          # worst first: the likeliest to fail for good
        for start in range(0, len(todo), TAIL_STOP_CHUNK):
            chunk = todo[start:start + TAIL_STOP_CHUNK]
            level(chunk, splits, y_splits, refine)
            if not (D[chunk] <= D_max).all():
                unrefined = len(todo) - start - len(chunk)
                break
    return {"actuator": act, "zoh": D, "unrefined": int(unrefined)}


def _cycle_cells(field, cells: np.ndarray) -> np.ndarray:
    """Indices of the cells (K, 2, 2) that a float sample of Ψ's limit cycle passes through (the cells any viable
    set containing the cycle must keep); empty if the field has no known cycle."""
    if field.cycle_point() is None:
        return np.zeros(0, int)
    pts = np.asarray(field.limit_cycle(), float)
    if pts.ndim != 2 or len(pts) == 0 or len(cells) == 0:
        return np.zeros(0, int)
    inside = ((pts[:, None, 0] >= cells[None, :, 0, 0]) & (pts[:, None, 0] <= cells[None, :, 0, 1])
              & (pts[:, None, 1] >= cells[None, :, 1, 0]) & (pts[:, None, 1] <= cells[None, :, 1, 1]))
    return np.nonzero(inside.any(axis=0))[0]


def _tube_cells(cells: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Indices of the cells (K, 2, 2) whose interior meets a box of ``boxes`` (M, 2, 2): cells never overlap, so
    a V covering the boxes holds every one of them (the cells a proved tail must keep, beyond the float cycle's)."""
    hit = np.zeros(len(cells), bool)
    for i in range(0, len(boxes), 64):
        b = boxes[i:i + 64]
        hit |= np.any((cells[None, :, 0, 0] < b[:, None, 0, 1]) & (cells[None, :, 0, 1] > b[:, None, 0, 0])
                      & (cells[None, :, 1, 0] < b[:, None, 1, 1]) & (cells[None, :, 1, 1] > b[:, None, 1, 0]), axis=0)
    return np.nonzero(hit)[0]


def _abstraction_horizon(paving: Paving, cell_size: float) -> dict:
    """Keyword arguments horizon/dt for :func:`~followset.viability.viable_set` when the field has no known
    period (its default, period/6, then falls back to 2π/6 s whatever the field's speed): the time to cross
    8 cells at the median |Ψ| of the INSIDE boxes' centres. Any horizon gives a sound V (it only sets the
    abstraction's step); this one keeps it from eroding at the one-cell granularity."""
    field = paving.field
    try:
        getattr(field, "period")
        return {}
    except (AttributeError, ValueError):
        pass
    c = paving.inside.mean(axis=2) if len(paving.inside) else np.zeros((0, 2))
    speed = float(np.median(np.linalg.norm(field(c), axis=1))) if len(c) else 0.0
    if not (math.isfinite(speed) and speed > 0):
        return {}
    horizon = min(8.0 * cell_size / speed, MAX_HORIZON)
    return {"horizon": horizon, "dt": horizon / 20}


def certified_cell_sizes(cell_size: float) -> tuple[float, ...]:
    """The cell sizes [m] a certificate asked for at ``cell_size`` may hold (its ``viable.cell_size``): that one,
    or a finer one of the tail proof's later attempts (``cell_size`` / TAIL_FINE^k, k ≤ :data:`TAIL_REFINEMENTS`; those
    below the certificate's eps never occur)."""
    return tuple(float(cell_size) / TAIL_FINE ** k for k in range(TAIL_REFINEMENTS + 1))


def _prove_tail(tp: dict, paving: Paving, cell_size: float, progress, tube=None) -> dict:
    """Try the tail proof at ``cell_size`` and, while only A7 fails (every per-cell check of the cycle's cells
    passed, the robust viable set cannot hold the cycle), again on cells :data:`TAIL_FINE` times finer, at most
    :data:`TAIL_REFINEMENTS` times and never finer than the paving's eps (the verifier's floor for
    ``viable.cell_size``): R and V_r, or why not (the reasons of every attempt). ``tube``:
    :func:`cycle_tube` of ``paving.field``."""
    tube = cycle_tube(paving.field) if tube is None else tube
    first = _prove_tail_at(tp, paving, cell_size, progress, tube)
    if first["V"] is not None or first["stage"] != "A7":
        return first
    reasons = [f"at {cell_size:g} m cells: {first['tail']['reason']}"]
    size = cell_size
    for _ in range(TAIL_REFINEMENTS):
        size = size / TAIL_FINE
        if size < paving.eps:            # the verifier's floor: a certificate's cells are never finer than its eps
            reasons.append(f"at {size:g} m cells: finer than eps = {paving.eps:g}: not tried")
            break
        n_split = split_cells_bound(np.asarray(paving.inside, float), size)
        if n_split > MAX_SPLIT_CELLS:
            reasons.append(f"at {size:g} m cells: {n_split:.3g} cells, more than the verifier's {MAX_SPLIT_CELLS}: "
                           f"not tried")
            break
        fine = _prove_tail_at(tp, paving, size, progress, tube)
        V = fine["V"]
        work = len(V.cells) * _taylor_steps(V.stats["horizon"], V.stats["dt"]) if V is not None else 0
        if V is not None and work <= MAX_FLOW_WORK:
            return fine
        reasons.append(f"at {size:g} m cells: " + (
            fine["tail"]["reason"] if V is None else
            f"proved, but V ({len(V.cells)} cells) exceeds the verifier's flow budget ({work} > {MAX_FLOW_WORK})"))
        if V is not None or fine["stage"] != "A7":
            break                    # finer cells cannot help a per-cell check, nor a budget already exceeded
    # not proved: the first attempt's record (its R, at the certificate's cell size), every attempt's reason
    first["tail"]["reason"] = "; ".join(reasons)
    return first


def _tail_record(tp: dict, reason: str = "") -> dict:
    """The manifest's ``tail`` before any check: not proved, no cell checked."""
    err = tp["error_set"]
    return {"proved": False, "reason": reason, "splits": TAIL_SPLITS, "checked_cells": 0, "robust_cells": 0,
            "dropped_actuator": 0, "dropped_zoh": 0, "zoh_min": None, "zoh_sup": None, "D_max": float(err.D_max),
            "disturbance": float(err.e_max)}


def _prove_tail_at(tp: dict, paving: Paving, cell_size: float, progress, tube) -> dict:
    """One attempt of the tail proof (A4, A5 per cell, then A7) on the INSIDE boxes split at ``cell_size``: R and
    V_r, or why not, and ``stage`` ("cells": a per-cell check stopped it, "A7": the robust viable set). Cheap
    refusal first: the cycle's cells must pass the per-cell checks (V_r must hold the cycle), so they are
    checked before all the others."""
    from .viability import split_cells, viable_set
    err = tp["error_set"]
    D_max = float(err.D_max)
    cells = split_cells(paving.inside, cell_size)
    out = _tail_record(tp)
    robust = np.zeros((0, 2, 2))
    # the cells V_r must keep: those of the float cycle and those meeting its validated tube (every tube box must
    # be covered), checked first, with every A4 level, so that a tail that cannot close is refused cheaply
    first = _cycle_cells(paving.field, cells)
    if tube is not None and len(cells):
        first = np.union1d(first, _tube_cells(cells, tube[1].boxes))
    if len(first):
        parts = [(True, first), (False, np.setdiff1d(np.arange(len(cells)), first))]
    else:        # no known cycle: a deterministic probe of at most PROBE_CELLS cells first, then the rest
        probe = np.unique(np.linspace(0, len(cells) - 1, min(PROBE_CELLS, len(cells))).astype(int))
        parts = [(False, probe), (False, np.setdiff1d(np.arange(len(cells)), probe))]
    for k, (on_cycle, part) in enumerate(parts):
        if not on_cycle:
            act = _actuator_checks(tp, cells[part], BULK_ACTUATOR_LEVELS)
        else:            # cheap refusal: a cycle cell failing A4 cannot be in R, whatever its ZOH bound
            act = _actuator_checks(tp, cells[part])
            if not act.all():
                out["checked_cells"] = int(len(part))
                out["dropped_actuator"] = int((~act).sum())
                out["reason"] = (f"the tail proof does not close on the limit cycle's cells (the float cycle's "
                                 f"and its tube's): {int((~act).sum())} of "
                                 f"{len(part)} fail actuator feasibility (A4: β for some error of E leaves the "
                                 f"interior of the agent's input set; ZOH bound not evaluated, D_max {D_max:.3g} "
                                 f"m/s³)")
                return {"tail": out, "robust": np.zeros((0, 2, 2)), "V": None, "stage": "cells"}
        chk = tail_cell_checks(tp, cells[part], actuator=act, stop_at_failure=on_cycle)
        ok_zoh = chk["zoh"] <= D_max
        keep = chk["actuator"] & ok_zoh
        out["checked_cells"] += int(len(part))
        out["dropped_actuator"] += int((~chk["actuator"]).sum())
        out["dropped_zoh"] += int((chk["actuator"] & ~ok_zoh).sum())
        fin = chk["zoh"][np.isfinite(chk["zoh"])]
        if len(fin):
            out["zoh_min"] = float(min(fin.min(), out["zoh_min"] if out["zoh_min"] is not None else math.inf))
        if keep.any():
            out["zoh_sup"] = max(float(chk["zoh"][keep].max()), out["zoh_sup"] or 0.0)
        robust = np.concatenate([robust, cells[part][keep]])
        if k == 0 and not on_cycle and not keep.any() and len(parts) > 1:
            out["reason"] = (f"no cell of a probe of {len(part)} passes the tail proof (actuator feasibility "
                             f"{int((~chk['actuator']).sum())} fail, ZOH bound "
                             f"{int((chk['actuator'] & ~ok_zoh).sum())})")
            return {"tail": out, "robust": np.zeros((0, 2, 2)), "V": None, "stage": "cells"}
        if on_cycle and not keep.all():
            zmin = out["zoh_min"] if out["zoh_min"] is not None else math.inf
            failing = chk["zoh"][chk["actuator"] & ~ok_zoh]
            fmin = float(failing.min()) if len(failing) else math.inf
            stop = (f"; {chk['unrefined']} of them not refined further: a cell that cannot pass decided it"
                    if chk["unrefined"] else "")
            out["reason"] = (f"the tail proof does not close on the limit cycle's cells (the float cycle's and "
                             f"its tube's): {int((~keep).sum())} of "
                             f"{len(part)} fail (actuator feasibility {int((~chk['actuator']).sum())}, ZOH bound "
                             f"{int((chk['actuator'] & ~ok_zoh).sum())}{stop}; ZOH bound of the failing cells "
                             f"{fmin:.3g} or more (of all of them {zmin:.3g} or more) vs D_max {D_max:.3g} m/s³ "
                             f"at control period {tp['control_period']} s)")
            return {"tail": out, "robust": np.zeros((0, 2, 2)), "V": None, "stage": "cells"}
    out["robust_cells"] = int(len(robust))
    if len(robust) == 0:
        out["reason"] = "no cell passes the tail proof (actuator feasibility and ZOH bound)"
        return {"tail": out, "robust": robust, "V": None, "stage": "cells"}
    R = Paving(box=np.asarray(paving.box, float), eps=float(paving.eps), inside=robust,
               undecided=np.zeros((0, 2, 2)), outside=np.zeros((0, 2, 2)), field=paving.field,
               robot=paving.robot, constraints=tuple(paving.constraints))
    # A7 by either sound route (followset.viability): the field's own time with the relative disturbance ε/v
    # (cheaper; the larger V at small ε/v), then real time with the absolute ε (the larger V at large ε/v).
    # V must cover the cycle's tube (must_cover): each route first bounds V from above on the cells nearest to
    # the tube, and stops there, at a fraction of the cost, when even that bound does not cover it
    must = None if tube is None else tube[1].boxes
    why = []
    for mode in ("rescaled", "real"):
        extra = _abstraction_horizon(R, cell_size) if mode == "rescaled" else {}
        V = viable_set(R, field=paving.field, cell_size=cell_size, progress=progress, disturbance=float(err.e_max),
                       speed=tp["speed"], time=mode, must_cover=must, **extra)
        if "stopped" in V.stats:
            why.append(f"{mode} time: cannot hold the cycle (decided on the {V.stats['explored_cells']} of "
                       f"{V.stats['candidate_cells']} cells nearest to its tube)")
            continue
        if len(V.cells) == 0:
            why.append(f"{mode} time: empty")
            continue
        cycle = check_cycle_in_viable(paving.field, V, tube=tube)
        if cycle.get("checked") and not cycle.get("inside_V"):
            why.append(f"{mode} time: the limit cycle is not inside it ({V.area:.0f} m²)")
            continue
        out["proved"] = True
        return {"tail": out, "robust": robust, "V": V, "stage": "A7"}
    out["reason"] = f"the robust viable set in R ({len(robust)} cells) does not hold the cycle: " + "; ".join(why)
    return {"tail": out, "robust": robust, "V": None, "stage": "A7"}


def certify(map_spec, eps: float = 0.1, cell_size: float = 0.5, progress: bool | None = None,
            require_cycle: bool = True) -> Certificate:
    """Build the certificate of a map (see the module docstring).

    The steps, each a claim :func:`verify_certificate` re-proves:

    1. the backup speed v (:func:`resolve_backup_speed`) and the error set E (:func:`tail_problem`);
    2. the robust follow set: SIVIA of γ for Ψ_v with every tracking error in E's bounding box (A6) under
       the map's constraints and the actuator envelope of the steady backup;
    3. the tail proof (``tail.proved``): R, the INSIDE cells where β stays in the interior of the agent's set
       for every error in E (A4) and the held-input mismatch D̄ is at most D_max (A5, S6), and V ⊂ R viable for
       ẏ = Ψ_v(y) + e, |e| ≤ e_max (A7), holding the limit cycle. When it does not close (the manifest says
       why), V is the viable set of the exact Ψ-flow in the robust follow set (no tail claim);
    4. the validated limit cycle of Ψ lies in V.

    ``require_cycle``: raise :class:`CertificateError` (code 5) when the validated
    limit cycle is not inside V, naming the first time and box where it leaves.
    """
    from . import __version__
    from .sivia import follow_set
    from .viability import viable_set
    t0 = time.perf_counter()
    prob = map_spec.problem()
    try:
        speed = resolve_backup_speed(map_spec)
    except ValueError as exc:
        raise CertificateError(f"map {map_spec.name!r}: the backup cannot fit the actuator envelope: {exc}", 5) \
            from None
    tp = tail_problem(map_spec, speed)
    err = tp["error_set"]
    error = (float(err.e_max), float(err.ed_max))
    paving = follow_set(field=tp["field"], robot=prob["robot"], constraints=tp["constraints"], box=prob["box"],
                        eps=eps, progress=progress, error=error)
    paving.field = prob["field"]      # the map's Ψ (streamlines); the enclosure above used Ψ_v and E
    paving.error = None
    tube = cycle_tube(prob["field"])      # one validated period of the cycle: the tail proof's and the cycle check's
    if map_spec.backup.prove_tail:
        attempt = _prove_tail(tp, paving, cell_size, progress, tube)
    else:                                # the permissive twin: the exact flow's V, the tail reported unproved
        attempt = {"tail": _tail_record(tp, "not tried: the map's backup asks for the exact flow's viable set "
                                            "(backup.prove_tail is false)"), "robust": np.zeros((0, 2, 2)), "V": None}
    tail, robust = attempt["tail"], attempt["robust"]
    V = attempt["V"]
    if V is None:
        log.warning("certificate for %r: %s; V is the exact flow's viable set (the shield reports the tail as "
                    "unproven)", map_spec.name, tail["reason"])
        V = viable_set(paving, cell_size=cell_size, progress=progress, **_abstraction_horizon(paving, cell_size))
    if len(V.cells) == 0:
        raise CertificateError(f"map {map_spec.name!r}: the viable set V is empty (robust follow set "
                               f"{paving.inside_area:.1f} m² at eps = {eps}, cell_size = {cell_size}, backup at "
                               f"{speed} m/s): no backup can be verified anywhere; try a finer eps", 5)
    cycle = check_cycle_in_viable(prob["field"], V, tube=tube)
    if require_cycle and cycle.get("checked") and not cycle["inside_V"]:
        where = (f"its validated tube leaves V at t = {cycle['first_bad_time']:.3f} s in box "
                 f"{cycle['first_bad_box']} ({100 * cycle['bad_fraction']:.1f}% of the tube)"
                 if "first_bad_box" in cycle else cycle.get("reason", ""))
        raise CertificateError(
            f"map {map_spec.name!r}: the backup field's limit cycle is not inside the viable set: {where}; "
            f"the cycle passes too close to an obstacle, the workspace edge or the hitch bound, the backup "
            f"speed v = {speed} m/s does not fit the envelope there, or the resolution is too coarse "
            f"(eps = {eps}, cell_size = {cell_size})", 5)
    man = {
        "format": CERT_FORMAT, "followset_version": __version__, "numpy_version": np.__version__,
        "map_name": map_spec.name, "map_sha256": map_spec.certificate_hash(),
        "robot": prob["robot"].to_dict(), "field": prob["field"].to_dict(),
        "constraints": [c.to_dict() for c in tp["constraints"]], "box": np.asarray(prob["box"]).tolist(),
        "eps": float(eps), "paving_stats": paving.stats,
        "viable": {k: V.stats[k] for k in ("cell_size", "horizon", "dt", "order", "candidate_cells",
                                           "kept_cells", "iterations", "raster")}
        | {"area": V.area, "time": V.stats.get("time", "rescaled")},
        "cycle": cycle, "seconds": 0.0,
        "envelope": tp["envelope"].to_dict(),
        "backup": {"map": map_spec.backup.to_dict(), "speed": speed, "field": tp["field"].to_dict()},
        "error_set": err.to_dict(), "tail": tail,
    }
    man["seconds"] = time.perf_counter() - t0
    log.info("certificate for %r: backup at %.2f m/s, %s; tail %s (%s); V %.0f m²; cycle in V: %s (%.1f s)",
             map_spec.name, speed, paving, "proved" if tail["proved"] else "NOT proved", tail["reason"] or
             f"R {len(robust)} cells", V.area, cycle.get("inside_V"), man["seconds"])
    cert = Certificate(man, paving, V.cells, robust)
    _BUILT_HERE.add(cert.content_digest())
    return cert


def verify_certificate(cert: Certificate, map_spec, where: str | None = None) -> dict:
    """Re-check a certificate object from scratch against its map; raise :class:`CertificateError` if it fails.

    Structural checks and the map match first (on an independent copy of the
    object as it is now, :meth:`Certificate.checked_copy`), then every claim is
    re-evaluated (module docstring): the error set E (exact rational check of its
    invariance inequality), INSIDE boxes directly for Ψ_v with E's errors (one
    interval evaluation of the box as a whole — not the builder's bisection), V
    non-empty, the raster and candidate count, the cycle claim; if the tail is
    claimed proved: R's cells among the INSIDE cells with A4 and the ZOH bound
    re-proved, V in R and invariant under the disturbance (flow enclosures of every
    cell, tube ⊂ R, image ⊂ V); otherwise V in the INSIDE cells and invariant for the
    exact flow. Returns a report (dict) on success.
    """
    from .error_set import check_ellipsoid
    from .sivia import classify_boxes
    from .raster import Raster
    from .viability import ViableSet, flow_enclosures, split_cells
    if not isinstance(cert, Certificate):
        raise ValueError(f"verify_certificate: parameter 'cert' must be a Certificate, got {type(cert).__name__}")
    where = where or f"certificate of map {jsoncheck.brief(cert.manifest.get('map_name'))}"
    cert = cert.checked_copy(map_spec, where)
    p = cert.paving
    cells = cert.viable_cells
    robust = cert.robust_cells
    man = cert.manifest["viable"]
    root = np.asarray(p.box, float)
    t0 = time.perf_counter()
    if len(cells) == 0:
        raise CertificateError(f"{where}: the viable set V is empty: no backup is verified anywhere", 5)
    speed = cert.backup_speed
    tp = tail_problem(map_spec, speed)
    err = tp["error_set"]
    if cert.manifest["error_set"] != err.to_dict():
        raise CertificateError(f"{where}: manifest 'error_set' is not the error set of the map's gains and error "
                               f"radius ({jsoncheck.brief(cert.manifest['error_set'])})", 5)
    try:
        check_ellipsoid(tp["ellipsoid"], tp["envelope"].tracking_k1, tp["envelope"].tracking_k0)
    except ValueError as exc:
        raise CertificateError(f"{where}: the error set's invariance inequality does not hold: {exc}", 5) from None
    error = (float(err.e_max), float(err.ed_max))
    tail = cert.manifest["tail"]
    proved = bool(tail["proved"])
    if float(tail["disturbance"]) != error[0] or float(tail["D_max"]) != float(err.D_max):
        raise CertificateError(f"{where}: manifest 'tail.disturbance' / 'tail.D_max' = {tail['disturbance']!r} / "
                               f"{tail['D_max']!r} are not E's bounds {error[0]!r} / {float(err.D_max)!r}", 5)
    verdicts = classify_boxes(tp["field"], p.robot, list(p.constraints), p.inside, error=error) \
        if len(p.inside) else np.zeros(0)
    bad = np.nonzero(verdicts != Verdict.INSIDE)[0]
    if bad.size:
        from . import __version__
        built_by = cert.manifest["followset_version"]
        hint = "" if built_by == __version__ else (
            f" (the certificate was built by followset {jsoncheck.brief(built_by)}, this is {__version__!r}, whose "
            f"interval engine may enclose some boxes differently: re-certify with this version)")
        raise CertificateError(f"{where}: {bad.size} INSIDE box(es) are not proven safe on re-evaluation, "
                               f"first {p.inside[bad[0]].tolist()}{hint}", 5)
    split = split_cells(p.inside, man["cell_size"])
    if proved:
        # R: cells of the split INSIDE boxes (exactly), each re-proved (A4, ZOH bound D̄ <= D_max)
        if len(robust) == 0:
            raise CertificateError(f"{where}: the tail is claimed proved but R is empty", 5)
        known = {c.tobytes() for c in np.ascontiguousarray(split)}
        stray = [i for i, c in enumerate(np.ascontiguousarray(robust)) if c.tobytes() not in known]
        if stray:
            raise CertificateError(f"{where}: robust cell {robust[stray[0]].tolist()} is not a cell of the INSIDE "
                                   f"paving", 5)
        checks = tail_cell_checks(tp, robust)
        fail = np.nonzero(~checks["actuator"] | ~(checks["zoh"] <= float(err.D_max)))[0]
        if fail.size:
            i = int(fail[0])
            raise CertificateError(f"{where}: robust cell {robust[i].tolist()} fails the tail proof on "
                                   f"re-evaluation (actuator feasible: {bool(checks['actuator'][i])}, ZOH bound "
                                   f"{checks['zoh'][i]:.4g} vs D_max {float(err.D_max):.4g})", 5)
        base_cells, what, dist = split_cells(robust, man["cell_size"]), "the robust cells R", error[0]
    else:
        base_cells, what, dist = split, "the INSIDE paving", 0.0
    # the builder's raster and candidate cells, recomputed (the file's are claims)
    raster = Raster.fitting(root, base_cells)
    ranges, on = raster.placed(base_cells)
    if [int(v) for v in raster.n] != list(man["raster"]) or int(on.sum()) != man["candidate_cells"]:
        raise CertificateError(f"{where}: manifest 'viable.raster' = {man['raster']} / 'viable.candidate_cells' = "
                               f"{man['candidate_cells']}, but {what} give "
                               f"{[int(v) for v in raster.n]} / {int(on.sum())}", 5)
    raster.build(ranges[on], np.ones(int(on.sum()), bool))
    if not raster.covered_cells(cells).all():
        i = int(np.nonzero(~raster.covered_cells(cells))[0][0])
        raise CertificateError(f"{where}: viable cell {cells[i].tolist()} is not inside {what}", 5)
    fe = flow_enclosures(p.field, cells, man["horizon"], man["dt"], man["order"], tubes=False,
                         disturbance=dist, speed=speed if dist > 0 or man["time"] == "real" else None,
                         time=man["time"])
    if not fe.ok.all():
        raise CertificateError(f"{where}: flow enclosure failed for {(~fe.ok).sum()} viable cell(s)", 5)
    owner, C0, C1, QQ, EE = fe.sweep_queries()
    J1 = C0.shape[0] // len(cells)
    is_image = (np.arange(len(owner)) % J1) == J1 - 1
    tube_ok = raster.covered_sweeps(C0[~is_image], C1[~is_image], QQ[~is_image], EE[~is_image])
    v_raster = Raster.union(root, split_cells(cells, man["cell_size"]), n=raster.n)
    img_ok = v_raster.covered_sweeps(C0[is_image], C1[is_image], QQ[is_image], EE[is_image])
    if not tube_ok.all():
        i = owner[~is_image][~tube_ok][0]
        raise CertificateError(f"{where}: the flow from viable cell {cells[i].tolist()} may leave {what}", 5)
    if not img_ok.all():
        i = owner[is_image][~img_ok][0]
        raise CertificateError(f"{where}: the flow from viable cell {cells[i].tolist()} may leave V", 5)
    # the cycle claim is re-proved, never taken from the file
    cycle = check_cycle_in_viable(p.field, ViableSet(cells, root, p.field, man["horizon"], man))
    claim = cert.manifest["cycle"]
    if (cycle["checked"], cycle.get("inside_V")) != (claim["checked"], claim.get("inside_V")):
        raise CertificateError(f"{where}: the file claims the limit cycle check gave checked = "
                               f"{claim['checked']}, inside_V = {claim.get('inside_V')}; re-run: checked = "
                               f"{cycle['checked']}, inside_V = {cycle.get('inside_V')}", 5)
    if proved and cycle.get("checked") and not cycle.get("inside_V"):
        raise CertificateError(f"{where}: the tail is claimed proved but the limit cycle is not inside V", 5)
    return {"valid": True, "map": map_spec.name, "inside_boxes": int(len(p.inside)),
            "robust_cells": int(len(robust)), "viable_cells": int(len(cells)), "tail_proved": proved,
            "backup_speed": speed, "cycle_inside_V": cycle.get("inside_V"),
            "seconds": time.perf_counter() - t0}


def verify(path, map_spec) -> dict:
    """Re-check a certificate file from scratch against its map (:func:`verify_certificate`)."""
    cert = Certificate.load(path, map_spec)
    return verify_certificate(cert, map_spec, where=str(path))


def default_cache_dir() -> Path:
    """``$FOLLOWSET_CACHE`` if set, else ``~/.cache/followset``."""
    import os
    env = os.environ.get("FOLLOWSET_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "followset"


def cached_certificate(map_spec, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5,
                       progress: bool | None = True) -> Certificate:
    """The map's certificate from the cache, built (with a progress bar) when missing.

    Same as ``followset.trust.trusted_certificate(None, map_spec, cache_dir, eps,
    cell_size)``: a cached file is used only if its trust record verifies (else it
    is verified from scratch, or rebuilt); concurrent callers build it once.
    """
    from .trust import trusted_certificate
    return trusted_certificate(None, map_spec, cache_dir=cache_dir, eps=eps, cell_size=cell_size,
                               progress=progress)
