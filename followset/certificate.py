"""Per-map safety certificates: the follow set, its viable subset, and a checked limit cycle.

A certificate for a map (:class:`followset.mapspec.MapSpec`) holds

* the follow set of the map's backup field Ψ under all the map's constraints
  (obstacles, workspace, hitch bound) for the map's robot — a :class:`Paving`;
* its viable subset V (:func:`followset.viability.viable_set`): cells from
  which the Ψ-flow provably never leaves the INSIDE paving;
* a validated check that Ψ's limit cycle lies in V (a validated tube of one
  period, every tube box covered by V's cells), or a clear failure saying which
  part of the cycle is not.

File format: one ``.npz`` with the arrays (``inside``, ``undecided``, ``outside``,
``viable``; float64 (K, 2, 2) boxes [box, axis, (lo, hi)]) and a JSON manifest
stored as UTF-8 bytes (``manifest``): format, map content hash, robot, field,
constraints, box, eps, paving stats, viable-set parameters and counts, the
cycle check, versions of followset and numpy, build time, a SHA-256 of the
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
           "default_cache_dir", "built_in_this_process", "check_cycle_in_viable", "CERT_FORMAT", "ARRAY_NAMES",
           "MAX_BOXES", "MAX_GRID", "MIN_ORDER", "MAX_ORDER", "MAX_HORIZON", "MAX_STEPS", "MAX_FLOW_WORK",
           "MAX_SPLIT_CELLS"]

log = logging.getLogger(__name__)

CERT_FORMAT = "followset.certificate/1"
ARRAY_NAMES = ("inside", "undecided", "outside", "viable")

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
             "constraints", "box", "eps", "paving_stats", "viable", "cycle", "seconds")
_HASHES = ("arrays_sha256", "manifest_sha256")
_VIABLE_KEYS = ("cell_size", "horizon", "dt", "order", "candidate_cells", "kept_cells", "iterations", "raster",
                "area")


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


def check_cycle_in_viable(field, viable, robot=None, constraints=()) -> dict:
    """Validated tube of one period of Ψ's limit cycle; every tube box must be covered by V."""
    from .raster import Raster
    from .validated import TaylorIntegrator
    y0 = field.cycle_point()   # the one limit-cycle finder (followset.cycles)
    if y0 is None:
        return {"checked": False, "reason": f"no known limit cycle for field type {type(field).__name__}"}
    tube = TaylorIntegrator(field, order=8, dt=field.period / 130, tube_width=0.2).integrate(y0, field.period)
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
    if man.get("format") != CERT_FORMAT:
        raise _bad(where, f"format {jsoncheck.brief(man.get('format'))}, expected {CERT_FORMAT!r}")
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


def _areas(b: np.ndarray) -> float:
    return float(np.prod(b[:, :, 1] - b[:, :, 0], axis=1).sum()) if len(b) else 0.0


def _check_arrays(arrays: dict, man: dict, where: str) -> None:
    """Every box finite, ordered, inside the search box; counts and areas as the manifest says."""
    root = np.asarray(man["box"], float)
    for k in ARRAY_NAMES:
        a = arrays[k]
        lo, hi = a[:, :, 0], a[:, :, 1]
        strict = k in ("inside", "viable")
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
    steps = math.ceil(float(vm["horizon"]) / float(vm["dt"]) - 1e-9)
    if len(V) * steps > MAX_FLOW_WORK:
        raise _bad(where, f"{len(V)} viable cells × {steps} Taylor steps exceed the verifier's budget of "
                          f"{MAX_FLOW_WORK}")
    ins = arrays["inside"]
    cell = float(vm["cell_size"])
    n_split = float(np.prod(np.maximum(1.0, 2.0 * (ins[:, :, 1] - ins[:, :, 0]) / cell), axis=1).sum()) \
        if len(ins) else 0.0
    if n_split > MAX_SPLIT_CELLS:
        raise _bad(where, f"the INSIDE boxes split into up to {n_split:.3g} cells of 'viable.cell_size' = "
                          f"{cell!r}, more than {MAX_SPLIT_CELLS}")


def _check_matches(man: dict, spec, where) -> None:
    problems = []
    if man["map_sha256"] != spec.content_hash():
        problems.append(f"map content hash {man['map_sha256'][:12]}… != {spec.content_hash()[:12]}… "
                        f"of map {spec.name!r}")
    if man["robot"] != spec.robot.to_dict():
        problems.append(f"robot {jsoncheck.brief(man['robot'])} != the map's {spec.robot.to_dict()}")
    if man["field"] != spec.field.to_dict():
        problems.append(f"field {jsoncheck.brief(man['field'])} != the map's {spec.field.to_dict()}")
    if man["constraints"] != [c.to_dict() for c in spec.constraints]:
        problems.append("constraints differ from the map's")
    if not np.array_equal(np.asarray(man["box"], float), np.asarray(spec.workspace, float)):
        problems.append(f"box {man['box']} != the map's workspace {[list(r) for r in spec.workspace]}")
    if problems:
        raise CertificateError(f"{where}: certificate does not match the map: " + "; ".join(problems), 3)


def _read_npz(path: Path) -> tuple[Any, dict[str, np.ndarray]]:
    """(manifest, arrays) of a certificate file; array headers are checked before any data is read."""
    names = ("manifest",) + ARRAY_NAMES
    with zipfile.ZipFile(path) as zf:
        members = set(zf.namelist())
        missing = [k for k in names if f"{k}.npy" not in members]
        if missing:
            raise _bad(str(path), f"not a certificate, missing {missing}")
        def check_header(k, shape, dtype):
            if k == "manifest":
                if dtype != np.uint8 or len(shape) != 1 or shape[0] > MAX_MANIFEST_BYTES:
                    raise _bad(str(path), f"the manifest must be at most {MAX_MANIFEST_BYTES} uint8 bytes, "
                                          f"got {dtype} {shape}")
            elif dtype != np.float64 or len(shape) != 3 or shape[1:] != (2, 2) or shape[0] > MAX_BOXES:
                raise _bad(str(path), f"array {k!r} must be float64 (K, 2, 2) with K <= {MAX_BOXES}, "
                                      f"got {dtype} {shape}")

        try:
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

    @property
    def map_hash(self) -> str:
        return self.manifest["map_sha256"]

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
                "viable": np.asarray(self.viable_cells, float)}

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

    def save(self, path) -> Path:
        """Write the certificate to ``path`` (the name is kept) atomically; returns the path."""
        man = dict(self.manifest)
        arrays = self.arrays()
        man["arrays_sha256"] = arrays_digest(arrays)
        man["manifest_sha256"] = _manifest_digest(man)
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
        if manifest.get("format") != CERT_FORMAT:
            raise _bad(where, f"format {jsoncheck.brief(manifest.get('format'))}, expected {CERT_FORMAT!r}")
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
            field, robot, constraints = map_spec.field, map_spec.robot, tuple(map_spec.constraints)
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
        return cls(manifest, paving, arrays["viable"])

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


def certify(map_spec, eps: float = 0.1, cell_size: float = 0.5, progress: bool | None = None,
            require_cycle: bool = True) -> Certificate:
    """Build the certificate of a map (see the module docstring).

    ``require_cycle``: raise :class:`CertificateError` (code 5) when the validated
    limit cycle is not inside V, naming the first time and box where it leaves.
    """
    from . import __version__
    from .sivia import follow_set
    from .viability import viable_set
    t0 = time.perf_counter()
    prob = map_spec.problem()
    paving = follow_set(eps=eps, progress=progress, **prob)
    V = viable_set(paving, cell_size=cell_size, progress=progress)
    cycle = check_cycle_in_viable(prob["field"], V)
    if require_cycle and cycle.get("checked") and not cycle["inside_V"]:
        where = (f"its validated tube leaves V at t = {cycle['first_bad_time']:.3f} s in box "
                 f"{cycle['first_bad_box']} ({100 * cycle['bad_fraction']:.1f}% of the tube)"
                 if "first_bad_box" in cycle else cycle.get("reason", ""))
        raise CertificateError(
            f"map {map_spec.name!r}: the backup field's limit cycle is not inside the viable set: {where}; "
            f"the cycle passes too close to an obstacle, the workspace edge or the hitch bound, or the "
            f"resolution is too coarse (eps = {eps}, cell_size = {cell_size})", 5)
    man = {
        "format": CERT_FORMAT, "followset_version": __version__, "numpy_version": np.__version__,
        "map_name": map_spec.name, "map_sha256": map_spec.content_hash(),
        "robot": prob["robot"].to_dict(), "field": prob["field"].to_dict(),
        "constraints": [c.to_dict() for c in prob["constraints"]], "box": np.asarray(prob["box"]).tolist(),
        "eps": float(eps), "paving_stats": paving.stats,
        "viable": {k: V.stats[k] for k in ("cell_size", "horizon", "dt", "order", "candidate_cells",
                                           "kept_cells", "iterations", "raster")} | {"area": V.area},
        "cycle": cycle, "seconds": time.perf_counter() - t0,
    }
    log.info("certificate for %r: %s; V %.0f m²; cycle in V: %s (%.1f s)", map_spec.name, paving, V.area,
             cycle.get("inside_V"), man["seconds"])
    cert = Certificate(man, paving, V.cells)
    _BUILT_HERE.add(cert.content_digest())
    return cert


def verify_certificate(cert: Certificate, map_spec, where: str | None = None) -> dict:
    """Re-check a certificate object from scratch against its map; raise :class:`CertificateError` if it fails.

    Structural checks and the map match first (on an independent copy of the
    object as it is now, :meth:`Certificate.checked_copy`), then every claim is
    re-evaluated (module docstring): INSIDE boxes directly (one interval
    evaluation of the box as a whole — not the builder's bisection), V non-empty and
    in the INSIDE cells, V's invariance (flow enclosures of every cell, tube ⊂
    INSIDE, image ⊂ V), the raster and candidate count, the cycle claim.
    Returns a report (dict) on success.
    """
    from .sivia import classify_boxes
    from .raster import Raster
    from .viability import ViableSet, flow_enclosures, split_cells
    if not isinstance(cert, Certificate):
        raise ValueError(f"verify_certificate: parameter 'cert' must be a Certificate, got {type(cert).__name__}")
    where = where or f"certificate of map {jsoncheck.brief(cert.manifest.get('map_name'))}"
    cert = cert.checked_copy(map_spec, where)
    p = cert.paving
    cells = cert.viable_cells
    man = cert.manifest["viable"]
    root = np.asarray(p.box, float)
    t0 = time.perf_counter()
    if len(cells) == 0:
        raise CertificateError(f"{where}: the viable set V is empty: no backup is verified anywhere", 5)
    verdicts = classify_boxes(p.field, p.robot, list(p.constraints), p.inside) if len(p.inside) else np.zeros(0)
    bad = np.nonzero(verdicts != Verdict.INSIDE)[0]
    if bad.size:
        raise CertificateError(f"{where}: {bad.size} INSIDE box(es) are not proven safe on re-evaluation, "
                               f"first {p.inside[bad[0]].tolist()}", 5)
    # the builder's raster and candidate cells, recomputed from the INSIDE boxes (the file's are claims)
    split = split_cells(p.inside, man["cell_size"])
    inside_raster = Raster.fitting(root, split)
    ranges, on = inside_raster.placed(split)
    if [int(v) for v in inside_raster.n] != list(man["raster"]) or int(on.sum()) != man["candidate_cells"]:
        raise CertificateError(f"{where}: manifest 'viable.raster' = {man['raster']} / 'viable.candidate_cells' = "
                               f"{man['candidate_cells']}, but the INSIDE boxes give "
                               f"{[int(v) for v in inside_raster.n]} / {int(on.sum())}", 5)
    inside_raster.build(ranges[on], np.ones(int(on.sum()), bool))
    if not inside_raster.covered_cells(cells).all():
        i = int(np.nonzero(~inside_raster.covered_cells(cells))[0][0])
        raise CertificateError(f"{where}: viable cell {cells[i].tolist()} is not inside the INSIDE paving", 5)
    fe = flow_enclosures(p.field, cells, man["horizon"], man["dt"], man["order"], tubes=False)
    if not fe.ok.all():
        raise CertificateError(f"{where}: flow enclosure failed for {(~fe.ok).sum()} viable cell(s)", 5)
    owner, C0, C1, QQ, EE = fe.sweep_queries()
    J1 = C0.shape[0] // len(cells)
    is_image = (np.arange(len(owner)) % J1) == J1 - 1
    tube_ok = inside_raster.covered_sweeps(C0[~is_image], C1[~is_image], QQ[~is_image], EE[~is_image])
    v_raster = Raster.union(root, split_cells(cells, man["cell_size"]), n=inside_raster.n)
    img_ok = v_raster.covered_sweeps(C0[is_image], C1[is_image], QQ[is_image], EE[is_image])
    if not tube_ok.all():
        i = owner[~is_image][~tube_ok][0]
        raise CertificateError(f"{where}: the flow from viable cell {cells[i].tolist()} may leave the "
                               f"INSIDE paving", 5)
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
    return {"valid": True, "map": map_spec.name, "inside_boxes": int(len(p.inside)),
            "viable_cells": int(len(cells)), "cycle_inside_V": cycle.get("inside_V"),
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
