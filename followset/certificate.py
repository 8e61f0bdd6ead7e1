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
``viable``) and a JSON manifest stored as UTF-8 bytes (``manifest``): format,
map content hash, robot, field, constraints, eps, viable-set parameters, the
cycle check, versions of followset and numpy, and a SHA-256 of the arrays.
Loading never unpickles (``allow_pickle=False``) and rejects a file whose arrays
or manifest do not match their hashes, or whose map hash differs from the map
it is used with.

Exit codes of ``followset verify``: 0 valid; 3 the certificate does not match
the map (map hash, robot, field or constraints); 4 the file was altered (hash
mismatch, unreadable); 5 re-evaluation failed (an INSIDE box or a V cell that
does not hold).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np

from .constraints import Verdict
from .paving import Paving, arrays_digest

__all__ = ["Certificate", "CertificateError", "certify", "verify", "cached_certificate", "default_cache_dir",
           "CERT_FORMAT"]

log = logging.getLogger(__name__)

CERT_FORMAT = "followset.certificate/1"


class CertificateError(ValueError):
    """A certificate that cannot be trusted; ``code`` is the CLI exit code (3, 4 or 5)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def _manifest_digest(man: dict) -> str:
    body = {k: v for k, v in man.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _cycle_point(field) -> np.ndarray | None:
    """A point of Ψ's attracting limit cycle (RK4 after transients), or None if unknown."""
    from .fields import Loiter, VanDerPol
    from .model import rk4_step
    if isinstance(field, Loiter):
        return np.array(field.center) + np.array([field.radius, 0.0])
    if isinstance(field, VanDerPol):
        y = np.array(field.center) + np.array([1.0 / field.scale, 0.0])
        dt = field.period / 400
        for _ in range(4000):  # 10 periods
            y = rk4_step(field, y, dt)
        return y
    return None


def check_cycle_in_viable(field, viable, robot=None, constraints=()) -> dict:
    """Validated tube of one period of Ψ's limit cycle; every tube box must be covered by V."""
    from .validated import TaylorIntegrator
    from .viability import _Raster
    y0 = _cycle_point(field)
    if y0 is None:
        return {"checked": False, "reason": f"no known limit cycle for field type {type(field).__name__}"}
    tube = TaylorIntegrator(field, order=8, dt=field.period / 130, tube_width=0.2).integrate(y0, field.period)
    cells = viable.cells
    if len(cells) == 0:
        return {"checked": True, "inside_V": False, "first_bad_time": 0.0, "reason": "V is empty"}
    raster = _Raster.union(np.asarray(viable.box, float), cells)
    ok = raster.covered(tube.boxes[:, :, 0], tube.boxes[:, :, 1])
    out = {"checked": True, "inside_V": bool(ok.all()), "cycle_point": y0.tolist(), "period": field.period,
           "tube_boxes": int(len(tube.boxes)), "final_width": tube.final_width}
    if not ok.all():
        k = int(np.nonzero(~ok)[0][0])
        out["first_bad_time"] = float(tube.t[k])
        out["first_bad_box"] = tube.boxes[k].tolist()
        out["bad_fraction"] = float((~ok).mean())
    return out


@dataclasses.dataclass
class Certificate:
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

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"inside": np.asarray(self.paving.inside, float),
                "undecided": np.asarray(self.paving.undecided, float),
                "outside": np.asarray(self.paving.outside, float),
                "viable": np.asarray(self.viable_cells, float)}

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        man = dict(self.manifest)
        man["arrays_sha256"] = arrays_digest(self._arrays())
        man["manifest_sha256"] = _manifest_digest(man)
        self.manifest = man
        with open(path, "wb") as fh:  # keep the user's file name (np.savez would append .npz)
            np.savez_compressed(fh, manifest=np.frombuffer(json.dumps(man, sort_keys=True).encode(), np.uint8),
                                **self._arrays())
        return path

    @classmethod
    def load(cls, path, map_spec=None) -> "Certificate":
        """Read and check a certificate file; with ``map_spec``, also check it is for that map."""
        from .constraints import constraint_from_dict
        from .fields import field_from_dict
        from .robot import TankTrailer
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = {"manifest", "inside", "undecided", "outside", "viable"} - set(data.files)
                if missing:
                    raise CertificateError(f"{path}: not a certificate, missing {sorted(missing)}", 4)
                man = json.loads(bytes(data["manifest"]).decode())
                arrays = {k: data[k] for k in ("inside", "undecided", "outside", "viable")}
        except CertificateError:
            raise
        except (OSError, ValueError, UnicodeDecodeError, KeyError, EOFError, zlib.error, zipfile.BadZipFile) as exc:
            raise CertificateError(f"{path}: unreadable certificate ({exc})", 4) from exc
        if man.get("format") != CERT_FORMAT:
            raise CertificateError(f"{path}: format {man.get('format')!r}, expected {CERT_FORMAT!r}", 4)
        if _manifest_digest(man) != man.get("manifest_sha256"):
            raise CertificateError(f"{path}: the manifest was altered (manifest_sha256 does not match)", 4)
        for k, a in arrays.items():
            if a.dtype != np.float64 or a.ndim != 3 or a.shape[1:] != (2, 2):
                raise CertificateError(f"{path}: array {k!r} must be float64 (K, 2, 2), got {a.dtype} {a.shape}", 4)
        if arrays_digest(arrays) != man.get("arrays_sha256"):
            raise CertificateError(f"{path}: the arrays were altered (arrays_sha256 does not match the manifest)", 4)
        if map_spec is not None:
            _check_matches(man, map_spec, path)
        paving = Paving(box=np.asarray(man["box"], float), eps=float(man["eps"]), inside=arrays["inside"],
                        undecided=arrays["undecided"], outside=arrays["outside"],
                        field=field_from_dict(man["field"]), robot=TankTrailer.from_dict(man["robot"]),
                        constraints=tuple(constraint_from_dict(c) for c in man["constraints"]),
                        stats=man.get("paving_stats", {}))
        return cls(man, paving, arrays["viable"])


def _check_matches(man: dict, spec, path) -> None:
    problems = []
    if man["map_sha256"] != spec.content_hash():
        problems.append(f"map content hash {man['map_sha256'][:12]}… != {spec.content_hash()[:12]}… "
                        f"of map {spec.name!r}")
    if man["robot"] != spec.robot.to_dict():
        problems.append(f"robot {man['robot']} != the map's {spec.robot.to_dict()}")
    if man["field"] != spec.field.to_dict():
        problems.append(f"field {man['field']} != the map's {spec.field.to_dict()}")
    if man["constraints"] != [c.to_dict() for c in spec.constraints]:
        problems.append("constraints differ from the map's")
    if problems:
        raise CertificateError(f"{path}: certificate does not match the map: " + "; ".join(problems), 3)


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
    return Certificate(man, paving, V.cells)


def verify(path, map_spec) -> dict:
    """Re-check a certificate from scratch against its map; raise :class:`CertificateError` if it fails.

    * hashes and map match (:meth:`Certificate.load`);
    * every INSIDE box is re-evaluated *directly* (one interval evaluation of the
      box as a whole — not the builder's bisection): it must be INSIDE;
    * V: every cell must lie in the INSIDE boxes, and V's invariance is recomputed
      (flow enclosures of every cell, tube ⊂ INSIDE, image ⊂ V).
    """
    from .sivia import classify_boxes
    from .viability import flow_enclosures
    cert = Certificate.load(path, map_spec)
    p = cert.paving
    t0 = time.perf_counter()
    verdicts = classify_boxes(p.field, p.robot, list(p.constraints), p.inside) if len(p.inside) else np.zeros(0)
    bad = np.nonzero(verdicts != Verdict.INSIDE)[0]
    if bad.size:
        raise CertificateError(f"{path}: {bad.size} INSIDE box(es) are not proven safe on re-evaluation, "
                               f"first {p.inside[bad[0]].tolist()}", 5)
    cells = cert.viable_cells
    man = cert.manifest["viable"]
    root = np.asarray(p.box, float)
    if len(cells):
        inside_raster = _raster_of(p.inside, root, man["raster"], man["cell_size"])
        if not inside_raster.covered_cells(cells).all():
            raise CertificateError(f"{path}: a viable cell is not inside the INSIDE paving", 5)
        fe = flow_enclosures(p.field, cells, man["horizon"], man["dt"], man["order"])
        if not fe.ok.all():
            raise CertificateError(f"{path}: flow enclosure failed for {(~fe.ok).sum()} viable cell(s)", 5)
        owner, C0, C1, QQ, EE = fe.sweep_queries()
        J1 = C0.shape[0] // len(cells)
        is_image = (np.arange(len(owner)) % J1) == J1 - 1
        tube_ok = inside_raster.covered_sweeps(C0[~is_image], C1[~is_image], QQ[~is_image], EE[~is_image])
        v_raster = _raster_of(cells, root, man["raster"], man["cell_size"])
        img_ok = v_raster.covered_sweeps(C0[is_image], C1[is_image], QQ[is_image], EE[is_image])
        if not tube_ok.all():
            i = owner[~is_image][~tube_ok][0]
            raise CertificateError(f"{path}: the flow from viable cell {cells[i].tolist()} may leave the "
                                   f"INSIDE paving", 5)
        if not img_ok.all():
            i = owner[is_image][~img_ok][0]
            raise CertificateError(f"{path}: the flow from viable cell {cells[i].tolist()} may leave V", 5)
    return {"valid": True, "map": map_spec.name, "inside_boxes": int(len(p.inside)),
            "viable_cells": int(len(cells)), "seconds": time.perf_counter() - t0}


def _raster_of(boxes: np.ndarray, root: np.ndarray, n, cell_size: float):
    """Raster (n cells per axis) of a union of dyadic boxes, split as the builder split them;
    boxes that do not sit on the raster are left out (coverage only gets more conservative)."""
    from .viability import _Raster, split_cells
    return _Raster.union(root, split_cells(boxes, cell_size), n=n)


def default_cache_dir() -> Path:
    """``$FOLLOWSET_CACHE`` if set, else ``~/.cache/followset``."""
    import os
    env = os.environ.get("FOLLOWSET_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "followset"


def cached_certificate(map_spec, cache_dir=None, eps: float = 0.1, cell_size: float = 0.5,
                       progress: bool | None = True) -> Certificate:
    """The map's certificate from the cache, built (with a progress bar) when missing.

    The file name holds the map's content hash, eps, cell size and the followset
    version; a cached file is used only after :meth:`Certificate.load` has checked
    its hashes and that it is for this very map — a stale, altered or foreign file
    is logged and rebuilt, never used.
    """
    import os

    from . import __version__
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = f"{map_spec.name}-{map_spec.content_hash()[:16]}-eps{eps:g}-cell{cell_size:g}-v{__version__}.cert"
    path = cache / key
    if path.exists():
        try:
            cert = Certificate.load(path, map_spec)
            if cert.manifest["eps"] == float(eps) and cert.manifest["viable"]["cell_size"] == float(cell_size):
                log.info("certificate for %r from cache %s", map_spec.name, path)
                return cert
            log.warning("cached certificate %s has other parameters; rebuilding", path)
        except CertificateError as exc:
            log.warning("cached certificate rejected (%s); rebuilding", exc)
    log.info("building the certificate of map %r (cached at %s)", map_spec.name, path)
    cert = certify(map_spec, eps=eps, cell_size=cell_size, progress=progress)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    cert.save(tmp)
    tmp.replace(path)  # atomic: a reader never sees a half-written file
    return cert
