"""A family of certified backups per map (issue #13): one certificate per member, built in parallel.

A map's backup family is its own field (member 0, ``main``) plus the members of its ``family`` list
(:class:`followset.mapspec.BackupMember`; :meth:`MapSpec.members` gives each member as a map of its own).
Every member gets today's full certificate (:func:`followset.certificate.certify`: robust follow set,
actuator envelope, tail proof, viable set, validated cycle), independently of the others, so

* members are certified in parallel (:func:`followset.parallel.run_tasks`: local processes by default, a
  Ray cluster with ``ray_address``), and cached one file per member under the member's content hash (the
  cache key includes the member's field and backup: adding or changing a member rebuilds only that one);
  a refusal is cached too (:func:`followset.trust.store_refusal`, HMAC under the user's key), so a refused
  member is not rebuilt by every shield that loads the family;
* a member that cannot be certified (its limit cycle leaves V, V empty, the backup does not fit the
  envelope: :class:`~followset.certificate.CertificateError` code 5) is *refused*, with the reason kept in
  the family; the others stay usable. Refusals cost permissiveness, never safety;
* :func:`verify_family` re-proves every certified member from scratch, exactly as ``verify`` does a map.

## The family file (``followset.family/1``)

One ``.npz`` holding a JSON manifest ``family`` ({format, map_name, map_sha256, members: [{name,
map_sha256, status, reason}]}) and, for each certified member ``i``, its certificate's manifest and arrays
under ``m<i>.manifest``, ``m<i>.inside``, ... (the format of :mod:`followset.certificate`, hashes
included). Loading checks every header before reading, every member against its member map (code 3 for
another map or family), and returns an *untrusted* :class:`Family`: the shield uses a family only through
:func:`trusted_family`, which trusts each member by its local trust record or verifies it from scratch.

## Trust of parallel results

A worker returns the certificate's manifest and arrays as data (nothing is unpickled from disk); the parent
re-checks them structurally (:meth:`Certificate.from_content`) and counts them as built by this user
(:func:`followset.certificate.register_built`), the same trust as a certificate computed in this process:
the worker processes, or the Ray cluster whose address you give, run this code on your behalf.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from . import certificate as _cert
from .atomic import atomic_write
from .certificate import ARRAY_NAMES, Certificate, CertificateError
from .mapspec import MapSpec
from .npzfile import NpyHeaderError, read_checked_member
from .parallel import run_tasks

__all__ = ["FAMILY_FORMAT", "Family", "FamilyMember", "certify_family", "trusted_family", "verify_family",
           "family_coverage", "is_family_file", "candidate_loiters", "design_family", "FREE_LOITER_RADII",
           "TIGHT_MIN_RADIUS"]

log = logging.getLogger(__name__)

FAMILY_FORMAT = "followset.family/1"
MAX_FAMILY_MANIFEST = 1 << 20      # [bytes] the family manifest


@dataclasses.dataclass(frozen=True)
class FamilyMember:
    """One member: its name, its map (:meth:`MapSpec.members`), its certificate or why it was refused."""

    name: str
    spec: MapSpec
    certificate: Certificate | None = None
    reason: str = ""                 #: why no certificate (refused), "" when certified

    @property
    def certified(self) -> bool:
        return self.certificate is not None


@dataclasses.dataclass(frozen=True)
class Family:
    """The certificates of a map's backup family, member 0 (``main``) first, in the map's order."""

    map_name: str
    map_sha256: str
    members: tuple[FamilyMember, ...]

    @property
    def certified(self) -> list[FamilyMember]:
        """The members that have a certificate, in the family's order."""
        return [m for m in self.members if m.certified]

    def manifest(self) -> dict:
        return {"format": FAMILY_FORMAT, "map_name": self.map_name, "map_sha256": self.map_sha256,
                "members": [{"name": m.name, "map_sha256": m.spec.content_hash(),
                             "status": "certified" if m.certified else "refused", "reason": m.reason}
                            for m in self.members]}

    def save(self, path) -> Path:
        """Write the family (every certified member's certificate and the refusals) to ``path`` atomically."""
        arrays: dict[str, np.ndarray] = {}
        for i, m in enumerate(self.members):
            if not m.certified:
                continue
            man, arr = m.certificate.stored_content()
            arrays[f"m{i}.manifest"] = np.frombuffer(json.dumps(man, sort_keys=True).encode(), np.uint8)
            arrays.update({f"m{i}.{k}": v for k, v in arr.items()})
        arrays["family"] = np.frombuffer(json.dumps(self.manifest(), sort_keys=True).encode(), np.uint8)
        return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))

    @classmethod
    def load(cls, path, map_spec: MapSpec) -> "Family":
        """Read and check a family file for ``map_spec`` (its family as the map defines it); untrusted."""
        path = Path(path)
        where = str(path)
        try:
            with zipfile.ZipFile(path) as zf:
                names = set(zf.namelist())
                if "family.npy" not in names:
                    raise _cert.malformed(where, "not a certificate family (no 'family' manifest)")
                man = _read_json_member(zf, "family", where)
                _check_family_manifest(man, map_spec, where)
                members = []
                for i, ((name, spec), entry) in enumerate(zip(map_spec.members(), man["members"])):
                    if entry["status"] == "refused":
                        members.append(FamilyMember(name, spec, None, entry["reason"]))
                        continue
                    missing = [k for k in ("manifest",) + ARRAY_NAMES if f"m{i}.{k}.npy" not in names]
                    if missing:
                        raise _cert.malformed(where, f"member {name!r}: missing {missing}")
                    mman = _read_json_member(zf, f"m{i}.manifest", where)
                    arrays = {k: read_checked_member(zf, f"m{i}.{k}", _cert.box_array_check(where)) for k in ARRAY_NAMES}
                    cert = Certificate.from_content(mman, arrays, spec, f"{where} member {name!r}")
                    members.append(FamilyMember(name, spec, cert, ""))
        except CertificateError:
            raise
        except NpyHeaderError as exc:
            raise _cert.malformed(where, str(exc)) from None
        except (OSError, ValueError, UnicodeDecodeError, KeyError, EOFError, zipfile.BadZipFile,
                NotImplementedError, RuntimeError, RecursionError, OverflowError) as exc:
            raise CertificateError(f"{path}: unreadable certificate family ({type(exc).__name__}: {exc})",
                                   4) from None
        return cls(man["map_name"], man["map_sha256"], tuple(members))


def is_family_file(path) -> bool:
    """True if ``path`` is a zip archive with a ``family`` manifest (a family file, not a single certificate)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return "family.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _read_json_member(zf, name: str, where: str) -> Any:
    limit = MAX_FAMILY_MANIFEST if name == "family" else _cert.MAX_MANIFEST_BYTES

    def check(k, shape, dtype):
        if dtype != np.uint8 or len(shape) != 1 or shape[0] > limit:
            raise _cert.malformed(where, f"{k!r} must be at most {limit} uint8 bytes, got {dtype} {shape}")
    return json.loads(bytes(read_checked_member(zf, name, check)).decode("utf-8"))


def _check_family_manifest(man: Any, map_spec: MapSpec, where: str) -> None:
    if not isinstance(man, dict):
        raise _cert.malformed(where, f"the family manifest must be a JSON object, got {type(man).__name__}")
    if man.get("format") != FAMILY_FORMAT:
        raise _cert.malformed(where, f"family format {str(man.get('format'))[:60]!r} is not {FAMILY_FORMAT!r}; "
                                f"re-certify the map's family")
    for k in ("map_name", "map_sha256", "members"):
        if k not in man:
            raise _cert.malformed(where, f"the family manifest misses {k!r}")
    if man["map_sha256"] != map_spec.content_hash():
        raise CertificateError(f"{where}: the family is for map {str(man['map_name'])[:80]!r} (hash "
                               f"{str(man['map_sha256'])[:12]}), not for map {map_spec.name!r} (hash "
                               f"{map_spec.content_hash()[:12]}; its family has {len(map_spec.family)} members)",
                               3)
    want = map_spec.members()
    got = man["members"]
    if not isinstance(got, list) or len(got) != len(want):
        raise _cert.malformed(where, f"the family lists {len(got) if isinstance(got, list) else got!r} members, the "
                                f"map has {len(want)}")
    for i, ((name, spec), e) in enumerate(zip(want, got)):
        if not isinstance(e, dict) or e.get("name") != name or e.get("map_sha256") != spec.content_hash():
            raise CertificateError(f"{where}: family member {i} is {str(e)[:120]}, the map's member {i} is "
                                   f"{name!r} (hash {spec.content_hash()[:12]})", 3)
        if e.get("status") not in ("certified", "refused") or not isinstance(e.get("reason"), str):
            raise _cert.malformed(where, f"family member {name!r}: status must be 'certified' or 'refused' with a "
                                    f"reason string, got {str(e)[:120]}")


# ------------------------------------------------------------------ building
def _certify_member(spec_dict: dict, eps: float, cell_size: float) -> dict:
    """Worker task: the certificate of one member map as plain data, or the refusal (code 5) with its reason."""
    spec = MapSpec.from_dict(spec_dict)
    try:
        cert = _cert.certify(spec, eps=eps, cell_size=cell_size, progress=False)
    except CertificateError as exc:
        if exc.code != 5:
            raise
        return {"refused": str(exc)}
    return {"manifest": cert.manifest, "arrays": cert.arrays()}


def _build_members(map_spec, members, todo, done, *, eps, cell_size, workers, ray_address, progress, cache_dir,
                   use_cache) -> None:
    """Certify ``members[i]`` for i in ``todo`` (in parallel) into ``done``; with ``use_cache`` store each
    (the caller holds their cache locks)."""
    from .trust import store_built, store_refusal
    if not todo:
        return
    log.info("certifying %d of %d members of map %r's backup family (%s)", len(todo), len(members),
             map_spec.name, f"Ray at {ray_address}" if ray_address else f"{workers or 'all'} local workers")
    # the longest first, so that the short ones fill the workers at the end: the members whose tail is to be proved
    # (a robust viable set, often twice the time of the others) before those with backup.prove_tail false
    todo = sorted(todo, key=lambda i: not members[i][1].backup.prove_tail)
    tasks = [(members[i][0], {"spec_dict": members[i][1].to_dict(), "eps": eps, "cell_size": cell_size})
             for i in todo]

    def take(k: int, r) -> None:
        """One finished member: re-checked, registered and cached while the workers build the others."""
        i = todo[k]
        name, spec = members[i]
        if not r.ok:
            raise CertificateError(f"map {map_spec.name!r}: certifying family member {name!r} failed:\n{r.error}",
                                   5)
        if "refused" in r.value:
            log.warning("family member %r of map %r refused: %s", name, map_spec.name, r.value["refused"])
            done[i] = FamilyMember(name, spec, None, r.value["refused"])
            if use_cache:
                store_refusal(spec, r.value["refused"], cache_dir, eps, cell_size)
            return
        cert = Certificate.from_content(r.value["manifest"], r.value["arrays"], spec,
                                        f"family member {name!r} (from a worker)", require_hashes=False)
        _cert.register_built(cert)
        if use_cache:
            store_built(cert, spec, cache_dir, eps, cell_size, locked=True)
        done[i] = FamilyMember(name, spec, cert)
        log.info("family member %r: V %.0f m², tail %s (%.1f s)", name, cert.manifest["viable"]["area"],
                 "proved" if cert.manifest["tail"]["proved"] else "not proved", r.seconds)

    run_tasks(_certify_member, tasks, workers=workers, ray_address=ray_address, progress=progress,
              desc=f"family of {map_spec.name}", on_result=take)


def certify_family(map_spec: MapSpec, eps: float = 0.1, cell_size: float = 0.5, workers: int | None = None,
                   ray_address: str | None = None, progress: bool | None = None,
                   cache_dir=None, use_cache: bool = False) -> Family:
    """The certificates of every member of ``map_spec``'s family (member 0 = the map's own field).

    Members run in parallel (``workers`` local processes, default the cores; or the Ray cluster at
    ``ray_address``). With ``use_cache``, members already in the cache (``cache_dir``) with a valid trust
    record are taken from it and the new ones are written to it (keyed by each member's content hash);
    so are refusals (:func:`followset.trust.store_refusal`: a refused member is not retried).
    A member refused with code 5 is kept as refused; any other error (a bug, code 4) is raised.
    """
    from .trust import cache_locks, cached_refusal, cached_trusted
    t0 = time.perf_counter()
    members = map_spec.members()
    done: dict[int, FamilyMember] = {}

    def cached(ids):
        out = []
        for i in ids:
            name, spec = members[i]
            cert = cached_trusted(spec, cache_dir, eps, cell_size) if use_cache else None
            refused = cached_refusal(spec, cache_dir, eps, cell_size) if use_cache and cert is None else None
            if cert is not None:
                done[i] = FamilyMember(name, spec, cert)
            elif refused is not None:      # this user's own earlier build refused it: not retried
                log.info("family member %r of map %r: refused by an earlier build (cached refusal; delete it to "
                         "retry): %s", name, map_spec.name, refused[:200])
                done[i] = FamilyMember(name, spec, None, refused)
            else:
                out.append(i)
        return out

    todo = cached(range(len(members)))
    if todo:
        # with the cache, the missing members' cache locks are held while they are re-checked, built and
        # stored: another process building the same members meanwhile is waited for, and its certificates used
        with (cache_locks([members[i][1] for i in todo], cache_dir, eps, cell_size) if use_cache
              else contextlib.nullcontext()):
            _build_members(map_spec, members, cached(todo), done, eps=eps, cell_size=cell_size, workers=workers,
                           ray_address=ray_address, progress=progress, cache_dir=cache_dir, use_cache=use_cache)
    fam = Family(map_spec.name, map_spec.content_hash(), tuple(done[i] for i in range(len(members))))
    if not fam.certified:
        raise CertificateError(f"map {map_spec.name!r}: no member of the backup family could be certified: "
                               + "; ".join(f"{m.name}: {m.reason[:200]}" for m in fam.members), 5)
    log.info("family of map %r: %d of %d members certified in %.1f s", map_spec.name, len(fam.certified),
             len(members), time.perf_counter() - t0)
    return fam


def trusted_family(source: "Family | str | Path | None", map_spec: MapSpec, cache_dir=None, eps: float = 0.1,
                   cell_size: float = 0.5, workers: int | None = None, ray_address: str | None = None,
                   progress: bool | None = None) -> Family:
    """The family the shield may use: every certified member trusted by its record or verified from scratch.

    ``source``: None (the cache, missing members built in parallel), a family file, or a :class:`Family`
    (each member's certificate is checked as it is now and copied).
    """
    from .trust import trusted_certificate
    if source is None:
        fam = certify_family(map_spec, eps, cell_size, workers, ray_address, progress, cache_dir, use_cache=True)
    elif isinstance(source, Family):
        if source.map_sha256 != map_spec.content_hash():
            raise CertificateError(f"trusted_family: the family is for map {source.map_name!r} (hash "
                                   f"{source.map_sha256[:12]}), not for {map_spec.name!r} (hash "
                                   f"{map_spec.content_hash()[:12]})", 3)
        fam = source
    elif isinstance(source, (str, Path)):
        fam = Family.load(source, map_spec)
    else:
        raise ValueError(f"trusted_family: parameter 'source' must be None, a path or a Family, "
                         f"got {type(source).__name__}")
    want = dict(map_spec.members())
    out = []
    for m in fam.members:
        if m.name not in want or want[m.name].content_hash() != m.spec.content_hash():
            raise CertificateError(f"trusted_family: member {m.name!r} is not a member of map {map_spec.name!r}", 3)
        cert = (trusted_certificate(m.certificate, want[m.name], cache_dir=cache_dir, eps=eps, cell_size=cell_size)
                if m.certified else None)
        out.append(FamilyMember(m.name, want[m.name], cert, m.reason))
    return Family(map_spec.name, map_spec.content_hash(), tuple(out))


def verify_family(family: Family, map_spec: MapSpec, where: str | None = None) -> dict:
    """Re-prove every certified member from scratch (:func:`followset.certificate.verify_certificate`)."""
    where = where or f"family of map {map_spec.name!r}"
    if family.map_sha256 != map_spec.content_hash():
        raise CertificateError(f"{where}: the family is for another map (hash {family.map_sha256[:12]}, the map's "
                               f"{map_spec.content_hash()[:12]})", 3)
    want = dict(map_spec.members())
    report = {"members": {}}
    for m in family.members:
        if not m.certified:
            report["members"][m.name] = {"status": "refused", "reason": m.reason}
            continue
        r = _cert.verify_certificate(m.certificate, want[m.name], f"{where} member {m.name!r}")
        report["members"][m.name] = {"status": "verified", **r}
    report["certified"] = sum(1 for m in family.members if m.certified)
    return report


# ------------------------------------------------------------------ coverage
def _cover_mask(cells: np.ndarray, pts: np.ndarray) -> np.ndarray:
    inside = np.zeros(len(pts), bool)
    for i in range(0, len(cells), 1024):
        c = cells[i:i + 1024]
        inside |= ((pts[:, None, 0] >= c[None, :, 0, 0]) & (pts[:, None, 0] <= c[None, :, 0, 1])
                   & (pts[:, None, 1] >= c[None, :, 1, 0]) & (pts[:, None, 1] <= c[None, :, 1, 1])).any(1)
    return inside


def _sample_points(map_spec: MapSpec, resolution: float):
    """Free points on a grid of spacing ``resolution`` (cell centres) and the points of each goal disc."""
    from .geometry import points_in_polygon
    if not (isinstance(resolution, (int, float)) and math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"family_coverage: parameter 'resolution' must be a number > 0 [m], got {resolution!r}")
    (x0, x1), (y0, y1) = map_spec.workspace
    X, Y = np.meshgrid(np.arange(x0 + resolution / 2, x1, resolution), np.arange(y0 + resolution / 2, y1, resolution))
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    free = np.ones(len(pts), bool)
    for poly in map_spec.obstacles:
        free &= ~points_in_polygon(poly, pts)
    goals = []
    for g in map_spec.goals:
        r = np.arange(-g.radius + resolution / 4, g.radius, resolution / 2)
        GX, GY = np.meshgrid(r, r)
        inside = GX ** 2 + GY ** 2 <= g.radius ** 2
        goals.append((g.name or str(g.center), np.stack([GX[inside] + g.center[0], GY[inside] + g.center[1]], 1)))
    return pts[free], goals


def _masks(cells, pts, goals):
    cells = np.asarray(cells, float)
    if len(cells) == 0:
        return np.zeros(len(pts), bool), [np.zeros(len(gp), bool) for _, gp in goals]
    return _cover_mask(cells, pts), [_cover_mask(cells, gp) for _, gp in goals]


def _summary(masks, n_free: int, goals, resolution: float) -> dict:
    union = np.zeros(n_free, bool)
    hit = [np.zeros(len(gp), bool) for _, gp in goals]
    for m, gm in masks:
        union |= m
        for h, x in zip(hit, gm):
            h |= x
    area = n_free * resolution ** 2
    cov = float(union.sum()) * resolution ** 2
    return {"free_area": area, "covered_area": cov, "coverage": cov / area if area else 0.0,
            "goals": {name: float(h.mean()) for (name, _), h in zip(goals, hit)},
            "per_member": [float(m.sum()) * resolution ** 2 for m, _ in masks]}


def family_coverage(viable_cells: "list[np.ndarray]", map_spec: MapSpec, resolution: float = 0.25) -> dict:
    """How much of the map the union of the members' viable sets covers (a figure, sampled, not a proof).

    ``viable_cells``: V's cells (K, 2, 2) of each member. On a grid of spacing ``resolution`` [m] (cell
    centres): ``free_area`` [m²] (points outside every obstacle), ``covered_area`` and ``coverage`` (share
    of the free area in the union of V), ``goals``: per goal disc, the share of its points in the union, and
    ``per_member``: the area each member covers.
    """
    pts, goals = _sample_points(map_spec, resolution)
    return _summary([_masks(c, pts, goals) for c in viable_cells], len(pts), goals, resolution)


# ------------------------------------------------------------------ designing a family
#: [m] radii of the free-space loiters :func:`candidate_loiters` proposes (largest first where they fit). 15 m is
#: there because the tail proof closes from it on: on paper (1 m/s, |e| ≤ 0.03 m/s), 15 m loiters at (6, −2) and
#: (−10, −10) and 18 m at (6, −2) prove their tails (certify 12-19 s), while 13 m at (6, −2) and (−10, −10) do
#: not, nor do the three 13 m loiters of the benchmark's padded paper family (the robust viable set comes out empty
#: on both routes: ~30 s each, the costliest outcome), and 11 m at (6, −2) stops at the ZOH bound (measured
#: 2026-12-18). Smaller radii stay for maps where nothing larger fits.
FREE_LOITER_RADII = (6.0, 9.0, 13.0, 15.0, 18.0)


#: [m] the smallest loiter radius given a proved twin by :func:`candidate_loiters` (``tight_backup``): below it no
#: tail closed in any measurement (5 m loiters of harbor at 0.6-1 m/s, |e| <= 0.005-0.03 m/s: A5 or A7 fails),
#: while 6 m ones do at 0.8-0.9 m/s, |e| <= 0.01 m/s (harbor's berth loiters, every goal of islands:0, 1, 3)
TIGHT_MIN_RADIUS = 6.0


def candidate_loiters(map_spec: MapSpec, goal_radii=(4.0, 5.0, 6.0, 8.0), free_radii=FREE_LOITER_RADII,
                      spacing: float = 8.0, directions: int = 12, clearance: float = 3.0,
                      goal_clearance: float = 1.5, speed: float = 1.0,
                      error_radius: float = 0.03, per_goal: int = 4, free: int = 12,
                      tight_backup=None) -> list:
    """Loiter members worth certifying (:class:`followset.mapspec.BackupMember`), best clearance first:

    * per goal disc, the ``per_goal`` circles through its centre (radius in ``goal_radii``, centre in one of
      ``directions`` directions from it) with the largest clearance ≥ ``goal_clearance`` [m], alternating
      counter-clockwise and clockwise, so that the goal disc lies in the band around the limit cycle;
    * across the free space, the ``free`` largest circles (radius in ``free_radii``, default
      :data:`FREE_LOITER_RADII`, centres on a grid of ``spacing`` [m]) with clearance ≥ ``clearance``,
      preferring large radii (wide, slowly curving backups: the tail proof closes there, design note of
      issue #12).

    Every member drives at ``speed`` [m/s] with tracking-error radius ``error_radius`` [m/s].
    ``tight_backup`` (a :class:`followset.envelope.Backup`, e.g. ``followset.mapspec.ISLANDS_TIGHT_BACKUP``):
    also a twin ``<name>-tight`` of every candidate of radius ≥ :data:`TIGHT_MIN_RADIUS`, the same circle at
    that backup (slower, a smaller E), where small loiters prove their tails; each twin is one more certificate
    to build (~10-30 s).
    """
    from .envelope import Backup
    from .fields import Loiter
    from .mapspec import BackupMember, goal_circles, loiter_clearance, tight_twins
    backup = Backup(speed=float(speed), error_radius=float(error_radius))
    out, seen = [], set()

    def add(tag, c, R, cw):
        key = (round(c[0], 2), round(c[1], 2), R, cw)
        if key in seen:
            return
        seen.add(key)
        out.append(BackupMember(f"{tag}-r{R:g}-{'cw' if cw else 'ccw'}-{len(out)}",
                                Loiter(center=(round(float(c[0]), 3), round(float(c[1]), 3)), radius=float(R),
                                       speed=float(speed), clockwise=bool(cw)), backup))

    for gi, g in enumerate(map_spec.goals):
        cands = goal_circles(map_spec, g, goal_radii, directions, goal_clearance)
        cands.sort(key=lambda t: -t[0])
        for j, (_, c, R) in enumerate(cands[:per_goal]):
            add(f"goal{gi}", c, R, j % 2 == 1)
    (x0, x1), (y0, y1) = map_spec.workspace
    grid = [(x, y) for x in np.arange(x0 + spacing / 2, x1, spacing) for y in np.arange(y0 + spacing / 2, y1, spacing)]
    cands = []
    for R in free_radii:
        for c in grid:
            clr = loiter_clearance(map_spec, c, R)
            if clr >= clearance:
                cands.append((R, clr, c))
    cands.sort(key=lambda t: (-t[0], -t[1]))
    picked: list = []
    for R, clr, c in cands:       # spread out: no two free circles with nearly the same centre and radius
        if any(abs(R - R2) < 1e-9 and math.hypot(c[0] - c2[0], c[1] - c2[1]) < max(R, spacing) for R2, c2 in picked):
            continue
        picked.append((R, c))
        add("free", c, R, False)
        if len(picked) >= free:
            break
    if tight_backup is None:
        return out
    if not isinstance(tight_backup, Backup):
        raise ValueError(f"candidate_loiters: parameter 'tight_backup' must be a Backup or None, got {tight_backup!r}")
    return out + list(tight_twins(out, tight_backup, TIGHT_MIN_RADIUS))


def design_family(map_spec: MapSpec, candidates=None, max_members: int = 10, min_gain: float = 0.01,
                  workers: int | None = None, ray_address: str | None = None, progress: bool | None = None,
                  eps: float = 0.1, cell_size: float = 0.5, resolution: float = 0.5,
                  cache_dir=None, use_cache: bool = False, prefer_proved: bool = False) -> tuple[MapSpec, dict]:
    """A map with a backup family chosen for coverage: every candidate (default :func:`candidate_loiters`)
    is certified (in parallel), then members are added greedily — first while some goal disc gains
    coverage, then while the union of V gains at least ``min_gain`` of the free area — up to
    ``max_members`` besides the map's own field.

    ``prefer_proved``: first the same greedy over the candidates whose tail is proved, scored on the union of
    the proved V only (where ``info["shield"]["verified"]`` holds and ``ShieldConfig.proved_only`` drives),
    then over all the others for the whole union. Give proved candidates with ``candidates`` or
    :func:`candidate_loiters`'s ``tight_backup``.

    Returns (the map with its ``family``, a report: the coverage of the whole union ``before`` / ``after``, of
    the proved members' union ``before_proved`` / ``after_proved``, every candidate's outcome and the names
    ``chosen``, in the order chosen). The certificates are not kept: certify the returned map (with
    ``use_cache``, the candidates' certificates go to the cache: the members chosen are then already
    certified)."""
    if not isinstance(prefer_proved, bool):
        raise ValueError(f"design_family: parameter 'prefer_proved' must be a bool, got {prefer_proved!r}")
    cands = list(candidate_loiters(map_spec) if candidates is None else candidates)
    trial = dataclasses.replace(map_spec, family=tuple(cands))
    fam = certify_family(trial, eps, cell_size, workers, ray_address, progress, cache_dir, use_cache)
    pts, goals = _sample_points(map_spec, resolution)
    masks = [_masks(m.certificate.viable_cells, pts, goals) if m.certified else None for m in fam.members]
    proved = [m.certified and bool(m.certificate.manifest["tail"]["proved"]) for m in fam.members]
    chosen: list[int] = []                            # indices in fam.members (0 is the map's own field)

    def union(ids, proved_only: bool) -> dict:
        return _summary([masks[i] for i in [0] + ids if masks[i] is not None and (proved[i] or not proved_only)],
                        len(pts), goals, resolution)

    def score(c):
        return (round(sum(c["goals"].values()), 9), c["coverage"])

    for proved_only in ((True, False) if prefer_proved else (False,)):
        cov = union(chosen, proved_only)
        pool = [i for i in range(1, len(fam.members))
                if masks[i] is not None and i not in chosen and (proved[i] or not proved_only)]
        while pool and len(chosen) < max_members:
            trials = {i: union(chosen + [i], proved_only) for i in pool}
            best = max(pool, key=lambda i: score(trials[i]))
            new = trials[best]
            goal_gain = sum(new["goals"].values()) - sum(cov["goals"].values())
            if goal_gain <= 1e-9 and new["coverage"] - cov["coverage"] < min_gain:
                break
            chosen.append(best)
            cov = new
            pool.remove(best)
    report = {"before": union([], False), "after": union(chosen, False),
              "before_proved": union([], True), "after_proved": union(chosen, True),
              "candidates": [{"name": m.name, "certified": m.certified, "reason": m.reason[:200],
                              "V": m.certificate.manifest["viable"]["area"] if m.certified else 0.0,
                              "tail_proved": proved[i + 1]}
                             for i, m in enumerate(fam.members[1:])],
              "chosen": [cands[i - 1].name for i in chosen]}
    return dataclasses.replace(map_spec, family=tuple(cands[i - 1] for i in chosen)), report
