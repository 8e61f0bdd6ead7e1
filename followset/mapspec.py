"""Maps: workspace, obstacles, hitch bound, start and goal regions, backup field.

A map is a JSON file (schema ``followset.map/1``) loaded into a frozen
:class:`MapSpec`. Pure Python/numpy: nothing here imports gymnasium or pymunk,
so followset (certificates), trailer_env (simulation) and the shield all read
the same object.

JSON schema (all lengths in metres, angles in degrees)::

    {
      "schema": "followset.map/1",           # optional, must match if given
      "name": "paper",                        # str
      "description": "...",                   # optional str
      "workspace": [[xmin, xmax], [ymin, ymax]],
      "obstacles": [                          # simple polygons, any orientation
        {"name": "rock", "vertices": [[x, y], ...]},   # or just [[x, y], ...]
        ...
      ],
      "hitch_bound_deg": 70.0,                # optional, default 70, in (0, 90)
      "robot": {"hitch": 1.0, "tank": [1.0, 0.6], "trailer": [0.6, 0.4]},  # optional
      "start": {"box": [[xmin, xmax], [ymin, ymax]],  # trailer centre
                "heading_deg": [lo, hi],      # trailer heading x4
                "speed": 1.0},                # optional, initial tank speed x5 [m/s]
      "goals": [{"name": "g0", "center": [x, y], "radius": r}, ...],   # >= 1 circle
      "field": {"type": "VanDerPol", "mu": 1.0, "scale": 0.1, "speed": 0.1},  # backup Ψ (its streamlines)
      "envelope": {"max_speed": 3.0, ...},    # optional: the agent's actuator envelope the backup must fit
                                              # (followset.envelope.Envelope; defaults = trailer_env's ActionLimits)
      "backup": {"speed": "auto",             # optional: how the backup drives (followset.envelope.Backup):
                 "reserve": 0.25,             #   constant trailer speed v [m/s] or "auto", the share of each
                 "error_radius": 0.1,         #   bound held back, the tracking-error radius [m/s] and the
                 "control_period": 0.1},      #   control period [s] the tail is proved for
      "family": [                             # optional: more certified backups (issue #13), each with its
        {"name": "east-ccw",                  #   own field and (optional, default: the map's) backup; the
         "field": {"type": "Loiter", ...},    #   shield may hand over to any of them (followset.family)
         "backup": {"speed": 1.0}}, ...]
    }

The map's own ``field`` and ``backup`` are member 0 of the family (named ``main``); member ``k`` is the
map with its field and backup, named ``<map>+<member>`` (:meth:`MapSpec.members`). Each member is
certified like a map of its own, so a member's certificate does not depend on the other members.

``envelope`` and ``backup`` are part of the map's content hash: a certificate
proves the backup for exactly that envelope, speed and control period.

Every error is a :class:`MapSpecError` (a ``ValueError``) naming the source and
the offending field, e.g. ``map 'my.json': obstacles[2]: self-intersecting``.

Map files are untrusted (they are downloaded and shared): nothing in one is
evaluated as code, and the loader refuses, with such an error,

* numbers that are not JSON numbers (``true``, ``"1"``) or not finite, and every
  coordinate, size and radius beyond ±:data:`~followset.jsoncheck.MAX_COORD` = 1e6 m;
  booleans where a boolean is expected (``clockwise``) must be ``true``/``false``;
* more than :data:`MAX_GOALS` goals, :data:`~followset.jsoncheck.MAX_POLYGONS`
  obstacles, :data:`~followset.jsoncheck.MAX_POLYGON_VERTICES` vertices per
  obstacle or :data:`~followset.jsoncheck.MAX_TOTAL_VERTICES` in all (the polygon
  checks are exact and quadratic: the counts bound memory and time);
* files over :data:`MAX_FILE_BYTES` (10 MiB), not UTF-8, empty, not a JSON
  object, or nested deeper than :data:`~followset.jsoncheck.MAX_DEPTH` levels;
* names over :data:`MAX_NAME_CHARS` characters, descriptions over
  :data:`MAX_DESCRIPTION_CHARS`, ``SympyField`` formulas over :data:`MAX_FORMULA_CHARS`,
  start speeds over :data:`MAX_START_SPEED`, start headings beyond ±:data:`MAX_HEADING_DEG`.

Built-in maps live in ``followset/data/maps/*.json`` (``paper``, ``harbor``);
:func:`generate_islands` makes seeded procedural island maps, also reachable
by name as ``"islands"`` or ``"islands:<seed>"``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import jsoncheck
from .atomic import atomic_write_text
from .constraints import HitchAngle, Obstacles, Workspace, convex_pieces, validate_polygon
from .envelope import Backup, Envelope
from .fields import VectorField, field_from_dict
from .jsoncheck import MAX_COORD, MAX_POLYGON_VERTICES, MAX_POLYGONS, MAX_TOTAL_VERTICES, brief
from .robot import TankTrailer

__all__ = ["MapSpec", "MapSpecError", "GoalRegion", "StartRegion", "load_map", "read_json", "builtin_map_names",
           "generate_islands", "goal_loiters", "tight_twins", "loiter_clearance", "BackupMember", "MAX_FAMILY", "MAIN_MEMBER", "SCHEMA", "MAPS_DIR", "MAX_FILE_BYTES", "MAX_GOALS", "MAX_NAME_CHARS",
           "MAX_DESCRIPTION_CHARS", "MAX_START_SPEED", "MAX_HEADING_DEG", "MAX_FORMULA_CHARS"]

logger = logging.getLogger(__name__)

SCHEMA = "followset.map/1"
MAPS_DIR = Path(__file__).parent / "data" / "maps"
_TOP_KEYS = {"schema", "name", "description", "workspace", "obstacles", "hitch_bound_deg", "robot", "family",
             "start", "goals", "field", "envelope", "backup"}
_REQUIRED = ("name", "workspace", "obstacles", "start", "goals", "field")

MAX_FILE_BYTES = 10 * 2**20     # [bytes] largest map file read
MAX_GOALS = 64                  # [-] goal discs of one map
MAX_FAMILY = 32                 # [-] backup members besides the map's own field (each is a certificate)
MAIN_MEMBER = "main"            # name of member 0: the map's own field and backup
MAX_NAME_CHARS = 200            # [-] map, obstacle and goal names
MAX_DESCRIPTION_CHARS = 20_000  # [-]
MAX_START_SPEED = 100.0         # [m/s] start.speed
MAX_HEADING_DEG = 720.0         # [deg] |start.heading_deg| (two turns either way)

#: how each field parameter a map may give is checked before :func:`~followset.fields.field_from_dict`
#: (number: finite, within ±MAX_COORD; the field classes check signs and ranges)
_FIELD_PARAMS = {"mu": "number", "scale": "number", "radius": "number", "speed": "number", "gain": "number",
                 "center": "point", "clockwise": "flag", "psi1": "formula", "psi2": "formula"}
MAX_FORMULA_CHARS = 2000        # [-] SympyField expressions (parsed by followset.fields)


class MapSpecError(ValueError):
    """A map file or dict is invalid; the message names the source and the field."""


def _object(v, where: str) -> Mapping:
    if not isinstance(v, Mapping):
        raise ValueError(f"{where}: expected an object, got {type(v).__name__}: {brief(v)}")
    return v


def _box(v, field) -> tuple[tuple[float, float], tuple[float, float]]:
    b = jsoncheck.numbers_array(v, (2, 2), field)
    if np.any(b[:, 0] >= b[:, 1]):
        raise ValueError(f"{field}: empty or inverted box (need lo < hi), got {b.tolist()}")
    return (tuple(map(float, b[0])), tuple(map(float, b[1])))


def _check_field_params(d, at: str = "field") -> None:
    """Type-check the parameters of a ``field`` object (its type and classes are field_from_dict's)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{at}: expected an object with a 'type' key, got {type(d).__name__}: {brief(d)}")
    if "type" not in d:
        raise ValueError(f"{at}.type: missing required field")
    jsoncheck.text(d["type"], f"{at}.type", MAX_NAME_CHARS)
    for k, v in d.items():
        if not isinstance(k, str):   # unknown names are field_from_dict's to report, per field type
            raise ValueError(f"{at}: parameter names must be strings, got {brief(k)}")
        kind = _FIELD_PARAMS.get(k)
        where = f"{at}.{k}"
        if kind == "number":
            jsoncheck.number(v, where)
        elif kind == "point":
            jsoncheck.numbers_array(v, (2,), where)
        elif kind == "flag":
            jsoncheck.flag(v, where)
        elif kind == "formula":
            jsoncheck.text(v, where, MAX_FORMULA_CHARS)


@dataclasses.dataclass(frozen=True)
class GoalRegion:
    """A disc the trailer centre y must enter."""

    center: tuple[float, float]   # [m]
    radius: float                 # [m]
    name: str = ""

    def distance(self, y) -> np.ndarray:
        """Distance [m] from points y (..., 2) to the goal centre."""
        y = np.asarray(y, dtype=float)
        return np.hypot(y[..., 0] - self.center[0], y[..., 1] - self.center[1])

    def contains(self, y) -> np.ndarray:
        return self.distance(y) <= self.radius

    def to_dict(self) -> dict:
        d = {"center": list(self.center), "radius": self.radius}
        if self.name:
            d["name"] = self.name
        return d


@dataclasses.dataclass(frozen=True)
class StartRegion:
    """Where episodes start: trailer centre in ``box``, trailer heading in ``heading_deg``."""

    box: tuple[tuple[float, float], tuple[float, float]]   # [m]
    heading_deg: tuple[float, float] = (0.0, 0.0)           # [deg] trailer heading x4
    speed: float = 1.0                                       # [m/s] initial tank speed x5

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """(y (2,), x4 [rad]) drawn uniformly."""
        (x0, x1), (y0, y1) = self.box
        y = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        h = math.radians(rng.uniform(*self.heading_deg)) if self.heading_deg[0] < self.heading_deg[1] \
            else math.radians(self.heading_deg[0])
        return y, h

    def to_dict(self) -> dict:
        return {"box": [list(r) for r in self.box], "heading_deg": list(self.heading_deg),
                "speed": self.speed}


@dataclasses.dataclass(frozen=True)
class BackupMember:
    """One more certified backup of a map: a field (its streamlines) and how the backup drives along it."""

    name: str                 # [A-Za-z0-9._-], unique in the map, not "main"
    field: VectorField
    backup: Backup = Backup()

    def to_dict(self) -> dict:
        return {"name": self.name, "field": self.field.to_dict(), "backup": self.backup.to_dict()}


@dataclasses.dataclass(frozen=True, eq=False)
class MapSpec:
    """A validated map. Build with :func:`load_map`, :meth:`from_dict` or :func:`generate_islands`."""

    name: str
    workspace: tuple[tuple[float, float], tuple[float, float]]   # [m] ((xmin, xmax), (ymin, ymax))
    obstacles: tuple[np.ndarray, ...]                             # CCW (n, 2) polygons [m]
    start: StartRegion
    goals: tuple[GoalRegion, ...]
    field: VectorField                                            # certified backup field Ψ
    hitch_bound_deg: float = 70.0                                 # [deg] internal collision bound
    robot: TankTrailer = TankTrailer()
    obstacle_names: tuple[str, ...] = ()
    description: str = ""
    envelope: Envelope = Envelope()                               # the agent's actuator envelope (ActionLimits)
    backup: Backup = Backup()                                     # backup speed, reserve, error radius, period
    family: tuple[BackupMember, ...] = ()                         # more certified backups (member 1, 2, ...)

    # ---------------------------------------------------------------- derived
    @property
    def hitch_bound(self) -> float:
        """Hitch bound [rad]."""
        return math.radians(self.hitch_bound_deg)

    @property
    def hitch(self) -> float:
        """ℓ [m]."""
        return self.robot.hitch

    @property
    def convex_pieces(self) -> tuple[np.ndarray, ...]:
        """Every obstacle split into CCW convex polygons whose union is exactly the obstacle."""
        cached = self.__dict__.get("_pieces")
        if cached is None:
            cached = tuple(p for poly in self.obstacles for p in convex_pieces(poly))
            object.__setattr__(self, "_pieces", cached)
        return cached

    @property
    def constraints(self) -> list:
        """followset constraints of this map: obstacles, workspace, hitch bound."""
        return [Obstacles(list(self.obstacles)), Workspace(self.workspace), HitchAngle(self.hitch_bound_deg)]

    def problem(self) -> dict:
        """Keyword arguments of :func:`followset.follow_set` for this map."""
        return {"field": self.field, "robot": self.robot, "constraints": self.constraints,
                "box": self.workspace}

    def members(self) -> list[tuple[str, "MapSpec"]]:
        """The backup family as (member name, map of that member), member 0 first (``main``: this map's own
        field and backup). Every member map has no family of its own, so its content hash (its certificate's
        key) depends on its field, backup and the shared geometry only: adding a member invalidates nothing."""
        base = dataclasses.replace(self, family=())
        out = [(MAIN_MEMBER, base)]
        for m in self.family:
            out.append((m.name, dataclasses.replace(base, name=f"{self.name}+{m.name}", field=m.field,
                                                    backup=m.backup)))
        return out

    @property
    def diameter(self) -> float:
        """Workspace diagonal [m]."""
        (x0, x1), (y0, y1) = self.workspace
        return math.hypot(x1 - x0, y1 - y0)

    # ---------------------------------------------------------------- (de)serialization
    def to_dict(self) -> dict:
        obs = []
        for i, p in enumerate(self.obstacles):
            o = {"vertices": p.tolist()}
            if i < len(self.obstacle_names) and self.obstacle_names[i]:
                o["name"] = self.obstacle_names[i]
            obs.append(o)
        d = {"schema": SCHEMA, "name": self.name, "workspace": [list(r) for r in self.workspace],
             "obstacles": obs, "hitch_bound_deg": self.hitch_bound_deg, "robot": self.robot.to_dict(),
             "start": self.start.to_dict(), "goals": [g.to_dict() for g in self.goals],
             "field": self.field.to_dict(), "envelope": self.envelope.to_dict(), "backup": self.backup.to_dict()}
        if self.family:       # absent when empty: maps without a family keep their content hash
            d["family"] = [m.to_dict() for m in self.family]
        if self.description:
            d["description"] = self.description
        return d

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2)
        if path is not None:
            atomic_write_text(path, text + "\n")
        return text

    def content_hash(self) -> str:
        """SHA-256 (hex) of the canonical JSON of everything but ``name`` and ``description``.

        Two maps with the same geometry, regions, robot and field hash equal even
        if named differently; any change to a number changes it. Certificates
        are cached under this key.
        """
        d = self.to_dict()
        d.pop("name", None)
        d.pop("description", None)
        blob = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode()).hexdigest()

    def certificate_hash(self) -> str:
        """The content hash a (single) certificate of this map is made for: that of member 0 (``main``), the
        map without its ``family`` (equal to :meth:`content_hash` when the map has no family). A family's
        members are certified separately (:mod:`followset.family`), so listing members invalidates nothing."""
        return dataclasses.replace(self, family=()).content_hash() if self.family else self.content_hash()

    def __eq__(self, other):
        return isinstance(other, MapSpec) and self.name == other.name \
            and self.content_hash() == other.content_hash()

    def __hash__(self):
        return hash(self.content_hash())

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "<dict>") -> "MapSpec":
        """Validate ``d`` against the schema; errors (:class:`MapSpecError`) name ``source`` and the field."""
        try:
            return cls._parse(d)
        except MapSpecError:
            raise
        except ValueError as exc:
            raise MapSpecError(f"map {source!r}: {exc}") from None

    @classmethod
    def _parse(cls, d) -> "MapSpec":
        # every error is a ValueError "<field path>: <problem>"; from_dict prefixes the source
        jsoncheck.check_depth(d, "")
        jsoncheck.check_keys(d, "", _TOP_KEYS, _REQUIRED)
        if "schema" in d and d["schema"] != SCHEMA:
            raise ValueError(f"schema: expected {SCHEMA!r}, got {brief(d['schema'])}")
        name = jsoncheck.text(d["name"], "name", MAX_NAME_CHARS, non_empty=True)
        workspace = _box(d["workspace"], "workspace")
        (wx0, wx1), (wy0, wy1) = workspace

        robot = TankTrailer.from_dict(d["robot"], "robot") if "robot" in d else TankTrailer()

        hb = jsoncheck.number(d.get("hitch_bound_deg", 70.0), "hitch_bound_deg", lo=0.0, hi=90.0,
                              lo_open=True, hi_open=True, unit="deg")

        raw_obs = jsoncheck.bounded_list(d["obstacles"], "obstacles", MAX_POLYGONS, what="polygons")
        polys, names, total = [], [], 0
        for i, o in enumerate(raw_obs):
            f = f"obstacles[{i}]"
            if isinstance(o, Mapping):
                jsoncheck.check_keys(o, f, {"name", "vertices"}, ("vertices",))
                verts, vf = o["vertices"], f + ".vertices"
                oname = jsoncheck.text(o.get("name", ""), f + ".name", MAX_NAME_CHARS)
            else:
                verts, vf, oname = o, f, ""
            verts = jsoncheck.bounded_list(verts, vf, MAX_POLYGON_VERTICES, what="vertices [x, y]")
            total += len(verts)
            if total > MAX_TOTAL_VERTICES:
                raise ValueError(f"{f}: the obstacles have more than {MAX_TOTAL_VERTICES} vertices in all")
            p = validate_polygon(jsoncheck.numbers_array(verts, (len(verts), 2), vf), name=f)
            if p[:, 0].min() < wx0 or p[:, 0].max() > wx1 or p[:, 1].min() < wy0 or p[:, 1].max() > wy1:
                raise ValueError(f"{f}: polygon leaves the workspace")
            polys.append(p)
            names.append(oname)

        st = jsoncheck.check_keys(d["start"], "start", {"box", "heading_deg", "speed"}, ("box",))
        sbox = _box(st["box"], "start.box")
        if sbox[0][0] < wx0 or sbox[0][1] > wx1 or sbox[1][0] < wy0 or sbox[1][1] > wy1:
            raise ValueError(f"start.box: must lie inside the workspace {workspace}, got {sbox}")
        hd = jsoncheck.numbers_array(st.get("heading_deg", [0.0, 0.0]), (2,), "start.heading_deg",
                                     bound=MAX_HEADING_DEG)
        if hd[0] > hd[1]:
            raise ValueError(f"start.heading_deg: need lo <= hi, got {hd.tolist()}")
        sp = jsoncheck.number(st.get("speed", 1.0), "start.speed", lo=0.0, lo_open=True, hi=MAX_START_SPEED,
                              unit="m/s")
        start = StartRegion(sbox, (float(hd[0]), float(hd[1])), sp)

        raw_goals = d["goals"]
        if not isinstance(raw_goals, list) or not raw_goals:
            raise ValueError(f"goals: expected a non-empty list of goal discs, got {brief(raw_goals)}")
        jsoncheck.bounded_list(raw_goals, "goals", MAX_GOALS, min_len=1, what="goal discs")
        goals = []
        for i, g in enumerate(raw_goals):
            f = f"goals[{i}]"
            jsoncheck.check_keys(g, f, {"name", "center", "radius"}, ("center", "radius"))
            c = jsoncheck.numbers_array(g["center"], (2,), f + ".center")
            r = g["radius"]
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not (0 < r <= MAX_COORD):
                raise ValueError(f"{f}.radius: must be a finite radius in (0, {MAX_COORD:g}] m, got {brief(r)}")
            if not (wx0 <= c[0] <= wx1 and wy0 <= c[1] <= wy1):
                raise ValueError(f"{f}.center: must lie inside the workspace {workspace}, got {c.tolist()}")
            gname = jsoncheck.text(g.get("name", ""), f + ".name", MAX_NAME_CHARS)
            goals.append(GoalRegion((float(c[0]), float(c[1])), float(r), gname))

        _check_field_params(d["field"])
        try:
            field = field_from_dict(d["field"])
        except (TypeError, ValueError) as exc:
            msg = str(exc)
            raise ValueError(msg if msg.startswith("field") else f"field: {msg}") from None

        envelope = Envelope.from_dict(_object(d.get("envelope", {}), "envelope"))
        backup = Backup.from_dict(_object(d.get("backup", {}), "backup"))
        desc = jsoncheck.text(d.get("description", ""), "description", MAX_DESCRIPTION_CHARS)
        family = _parse_family(d.get("family", []), backup)
        return cls(name=name, workspace=workspace, obstacles=tuple(polys), start=start,
                   goals=tuple(goals), field=field, hitch_bound_deg=hb, robot=robot,
                   obstacle_names=tuple(names), description=desc, envelope=envelope, backup=backup,
                   family=family)


def _parse_family(raw, default_backup: Backup) -> tuple[BackupMember, ...]:
    """The ``family`` list: members with a portable unique name, a field and an optional backup."""
    raw = jsoncheck.bounded_list(raw, "family", MAX_FAMILY, what="backup members")
    out, seen = [], {MAIN_MEMBER}
    for i, m in enumerate(raw):
        f = f"family[{i}]"
        jsoncheck.check_keys(m, f, {"name", "field", "backup"}, ("name", "field"))
        name = jsoncheck.text(m["name"], f + ".name", 64, non_empty=True)
        if not re.fullmatch(r"[A-Za-z0-9._-]+", name):
            raise ValueError(f"{f}.name: must use only letters, digits and . _ - (it names a cache file), "
                             f"got {brief(name)}")
        if name in seen:
            raise ValueError(f"{f}.name: {name!r} is used twice" if name != MAIN_MEMBER else
                             f"{f}.name: {MAIN_MEMBER!r} is the map's own field (member 0)")
        seen.add(name)
        _check_field_params(m["field"], f + ".field")
        try:
            field = field_from_dict(m["field"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{f}.field: {exc}") from None
        backup = Backup.from_dict(_object(m["backup"], f + ".backup")) if "backup" in m else default_backup
        out.append(BackupMember(name, field, backup))
    return tuple(out)


# ---------------------------------------------------------------- loading
def builtin_map_names() -> list[str]:
    """Names of the JSON maps shipped in ``followset/data/maps`` (plus ``islands``)."""
    return sorted(p.stem for p in MAPS_DIR.glob("*.json")) + ["islands"]


def load_map(map: "str | os.PathLike | Mapping | MapSpec" = "paper") -> MapSpec:
    """A :class:`MapSpec` from a built-in name, ``"islands[:seed]"``, a JSON path, a dict or a MapSpec.

    Files are read as untrusted input (see the module docstring for the limits);
    every error is a :class:`MapSpecError` naming the file.
    """
    if isinstance(map, MapSpec):
        return map
    if isinstance(map, Mapping):
        return MapSpec.from_dict(map)
    s = os.fspath(map) if isinstance(map, (str, os.PathLike)) else None
    if not isinstance(s, str):
        raise MapSpecError(f"map: expected a name, a path, a dict or a MapSpec, got {type(map).__name__}: "
                           f"{brief(map)}")
    if s == "islands" or s.startswith("islands:"):
        seed = s.partition(":")[2] or "0"
        try:
            n = int(seed)
        except ValueError:
            n = -1
        if n < 0:
            raise MapSpecError(f"map {brief(s)}: the islands seed must be an integer >= 0, got {brief(seed)}")
        return generate_islands(n)
    path = Path(s)
    if not path.suffix and (MAPS_DIR / f"{s}.json").is_file():
        path = MAPS_DIR / f"{s}.json"
    if not path.is_file():
        raise MapSpecError(f"map {brief(s)}: no such built-in map or file; built-ins: {builtin_map_names()}")
    spec = MapSpec.from_dict(read_json(path, what="map"), source=str(path))
    logger.debug("loaded map %s from %s (hash %s)", spec.name, path, spec.content_hash()[:12])
    return spec


def read_json(path: str | os.PathLike, what: str = "map", max_bytes: int = MAX_FILE_BYTES) -> Any:
    """The JSON value of the UTF-8 file ``path``, read as untrusted input.

    Refuses (:class:`MapSpecError` ``"<what> '<path>': ..."``) a file over
    ``max_bytes``, one that cannot be read, is not UTF-8 (a binary file), is
    empty, is not JSON, or nests beyond what the parser's recursion allows.
    ``NaN`` / ``Infinity`` are refused too (not JSON; the number checks would
    reject them anyway).
    """
    src = f"{what} {str(path)!r}"
    try:
        with open(path, "rb") as fh:
            raw = fh.read(max_bytes + 1)     # never more than the limit in memory
    except OSError as exc:
        raise MapSpecError(f"{src}: cannot read the file ({exc.strerror or exc})") from None
    if len(raw) > max_bytes:
        raise MapSpecError(f"{src}: file larger than {max_bytes} bytes; not a map")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MapSpecError(f"{src}: not UTF-8 text (a binary file?): byte {raw[exc.start]:#04x} at offset "
                           f"{exc.start}") from None
    if not text.strip():
        raise MapSpecError(f"{src}: the file is empty")

    def no_constant(name: str):
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(text, parse_constant=no_constant)
    except RecursionError:
        raise MapSpecError(f"{src}: invalid JSON: nested too deeply") from None
    except ValueError as exc:   # json.JSONDecodeError, NaN / Infinity, integers of > 4300 digits
        msg = str(exc)
        raise MapSpecError(f"{src}: invalid JSON: {msg[:200]}{' ...' if len(msg) > 200 else ''}") from None


# ---------------------------------------------------------------- backup families
def loiter_clearance(map_spec: "MapSpec", center, radius: float, n: int = 256) -> float:
    """[m] smallest distance from the circle (center, radius) to the obstacles and the workspace walls
    (negative: it crosses one), on ``n`` points of the circle: a geometric pre-filter of candidate backups,
    not a proof (the certificate decides)."""
    from .geometry import signed_distance_to_polygon
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    pts = np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], 1)
    (x0, x1), (y0, y1) = map_spec.workspace
    d = np.minimum.reduce([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]])
    for poly in map_spec.obstacles:
        d = np.minimum(d, signed_distance_to_polygon(pts, poly))
    return float(d.min())


GOAL_LOITER_RADII = (6.0, 5.0)  # [m] goal loiters, tried in order: the circle passes through the goal centre
GOAL_LOITER_CLEARANCE = 2.5     # [m] least distance of such a circle from obstacles and walls


def goal_circles(map_spec: "MapSpec", goal, radii, directions: int = 16,
                 min_clearance: float = -math.inf) -> list[tuple[float, tuple[float, float], float]]:
    """The circles through ``goal``'s centre: for each radius of ``radii`` [m] (in order) and each of
    ``directions`` directions, the centre at that distance (rounded to the mm, as maps store it), as
    ``(clearance [m], centre, radius)`` in that order, those with clearance ≥ ``min_clearance`` only.
    The one generator of goal loiters (:func:`goal_loiters`, :func:`followset.family.candidate_loiters`)."""
    out = []
    for radius in radii:
        for k in range(directions):
            a = 2 * math.pi * k / directions
            c = (round(goal.center[0] + radius * math.cos(a), 3), round(goal.center[1] + radius * math.sin(a), 3))
            clr = loiter_clearance(map_spec, c, radius)
            if clr >= min_clearance:
                out.append((clr, c, float(radius)))
    return out


def goal_loiters(map_spec: "MapSpec", radii=GOAL_LOITER_RADII, clearance: float = GOAL_LOITER_CLEARANCE,
                 directions: int = 16, backup: Backup | None = None) -> tuple[BackupMember, ...]:
    """One loiter member per goal disc: of the circles through the goal's centre (radius: the first of
    ``radii`` [m] that fits; centres in ``directions`` directions from the goal, :func:`goal_circles`), the
    one farthest from obstacles and walls (the first of near-ties), if at least ``clearance`` [m];
    counter-clockwise, at the map's backup (or ``backup``). The goal disc then lies in the band around the
    member's limit cycle, where its viable set is widest. Geometry only: certification decides."""
    from .fields import Loiter
    out = []
    for gi, g in enumerate(map_spec.goals):
        best = None
        for radius in radii:
            for clr, c, r in goal_circles(map_spec, g, (radius,), directions, clearance):
                if best is None or clr > best[0] + 1e-9:
                    best = (clr, c, r)
            if best is not None:
                break
        if best is not None:
            name = f"goal-{g.name}" if g.name and re.fullmatch(r"[A-Za-z0-9._-]+", g.name) else f"goal-{gi}"
            out.append(BackupMember(name, Loiter(center=best[1], radius=float(best[2]), speed=1.0),
                                    backup or map_spec.backup))
    return tuple(out)


def tight_twins(members, backup: Backup, min_radius: float = 0.0) -> tuple[BackupMember, ...]:
    """The proved-tail twins of loiter ``members``: for each one whose field's radius is ≥ ``min_radius`` [m], a
    member ``<name>-tight`` on the same field at ``backup`` (slower, a smaller E: where small loiters prove their
    tails). The one place the ``-tight`` convention is made (:func:`generate_islands`,
    :func:`followset.family.candidate_loiters`)."""
    if not isinstance(backup, Backup):
        raise ValueError(f"tight_twins: parameter 'backup' must be a Backup, got {backup!r}")
    return tuple(BackupMember(f"{m.name}-tight", m.field, backup) for m in members
                 if getattr(m.field, "radius", math.inf) >= min_radius)


# ---------------------------------------------------------------- procedural islands
#: the islands maps' backup: their loiter (radius 21 m) at 1 m/s with tracking errors |e| <= 0.03 m/s. The tail
#: proof (followset.error_set S6 and the real-time robust viable set) closes there; at the "auto" speed
#: (2.1 m/s) the held-input mismatch bound exceeds its budget on the circle (benchmarks/bench_proof.py)
ISLANDS_BACKUP = Backup(speed=1.0, error_radius=0.03)
#: the goal loiters' proved twins (``goal-<name>-tight``): the same 6 m circle, slower and with a smaller E. At
#: ISLANDS_BACKUP a 6 m loiter's tail does not close (A5: ~20 of its ~110 cycle cells exceed D_max); at 0.9 m/s,
#: |e| <= 0.01 m/s it does (A5 and A7, V on 0.25 m cells) on the 9 goals of islands:0, 1 and 3 (V 600-900 m²
#: each, against 690-1020 for the unproved twin; 66-68 % of the goal disc against 99-100 %; certify 21-28 s
#: against 8-10). 1 m/s at 0.01 passes A5 but not A7; 0.8 m/s passes with a smaller V (measured 2026-12-18)
ISLANDS_TIGHT_BACKUP = Backup(speed=0.9, error_radius=0.01)


def generate_islands(seed: int = 0, n_islands: int = 7, size: float = 60.0, radius: tuple[float, float] = (2.5, 6.0),
                     n_vertices: tuple[int, int] = (6, 11), clearance: float = 4.0,
                     goal_radius: float = 3.0, field_speed: float = 2.0,
                     backup: Backup = ISLANDS_BACKUP, family: bool = True,
                     tight_backup: Backup | None = ISLANDS_TIGHT_BACKUP) -> MapSpec:
    """A seeded map of star-shaped islands in the square workspace [-size/2, size/2]².

    Islands are star-shaped polygons (sorted angles, jittered radii in
    ``radius`` [m]) placed by rejection so that their discs keep ``clearance``
    [m] from each other, from the start box (left edge), from the goal discs
    (east, north, south) and from the backup field's path: a
    :class:`~followset.fields.Loiter` circle of radius 0.35·size around the
    origin at ``field_speed`` [m/s]. Same seed -> same map (same content hash).
    ``backup`` (:class:`~followset.envelope.Backup`): how the certified backup drives; the default,
    :data:`ISLANDS_BACKUP`, is the speed and error radius at which the tail proof closes on these maps.
    ``family``: add a backup family member per goal (:func:`goal_loiters`, issue #13) and, unless
    ``tight_backup`` is None, its twin ``goal-<name>-tight`` on the same circle at ``tight_backup``
    (default :data:`ISLANDS_TIGHT_BACKUP`, where the goal loiters' tails are proved: the shield tries proved
    members first, and ``ShieldConfig.proved_only`` then keeps a member per goal).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"generate_islands: parameter 'seed' must be an int, got {seed!r}")
    if not (isinstance(n_islands, (int, np.integer)) and n_islands >= 0):
        raise ValueError(f"generate_islands: parameter 'n_islands' must be an int >= 0, got {n_islands!r}")
    if not (size > 4 * radius[1] and 0 < radius[0] <= radius[1]):
        raise ValueError(f"generate_islands: need 0 < radius[0] <= radius[1] < size/4, got size={size}, radius={radius}")
    if tight_backup is not None and not isinstance(tight_backup, Backup):
        raise ValueError(f"generate_islands: parameter 'tight_backup' must be a Backup or None, got {tight_backup!r}")
    rng = np.random.default_rng(seed)
    h = size / 2
    start_box = ((-h + 3.0, -h + 8.0), (-5.0, 5.0))
    goals = [GoalRegion((h - 8.0, float(rng.uniform(-h + 10, h - 10))), goal_radius, "east"),
             GoalRegion((float(rng.uniform(-5, 10)), h - 8.0), goal_radius, "north"),
             GoalRegion((float(rng.uniform(-5, 10)), -h + 8.0), goal_radius, "south")]
    loiter_radius = 0.35 * size     # the backup field's circle, kept free of islands
    keep_out = [(np.array([(start_box[0][0] + start_box[0][1]) / 2, 0.0]), 6.0)]
    keep_out += [(np.array(g.center), g.radius) for g in goals]
    polys, names = [], []
    tries = 0
    while len(polys) < n_islands and tries < 200 * max(n_islands, 1):
        tries += 1
        R = rng.uniform(*radius)
        c = rng.uniform(-h + R + 1.0, h - R - 1.0, size=2)
        if any(np.hypot(*(c - k)) < R + r + clearance for k, r in keep_out):
            continue
        if abs(np.hypot(*c) - loiter_radius) < R + clearance:
            continue
        m = int(rng.integers(n_vertices[0], n_vertices[1] + 1))
        ang = (np.arange(m) + rng.uniform(-0.35, 0.35, m)) * (2 * np.pi / m)   # increasing: star-shaped
        rad = R * rng.uniform(0.55, 1.0, m)
        verts = np.round(c + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1), 3)
        try:
            p = validate_polygon(verts, name=f"island {len(polys)}")
        except ValueError:
            continue
        polys.append(p)
        names.append(f"island-{len(polys) - 1}")
        keep_out.append((c, R))
    if len(polys) < n_islands:
        logger.warning("generate_islands(seed=%d): placed %d of %d islands", seed, len(polys), n_islands)
    from .fields import Loiter
    spec = MapSpec(name=f"islands:{seed}", workspace=((-h, h), (-h, h)), obstacles=tuple(polys),
                   start=StartRegion(start_box, (-30.0, 30.0), 1.0), goals=tuple(goals),
                   field=Loiter(center=(0.0, 0.0), radius=loiter_radius, speed=float(field_speed)),
                   obstacle_names=tuple(names), backup=backup,
                   description=f"procedural islands, seed {seed}, {len(polys)} islands; backup family: "
                               f"the loiter of radius {loiter_radius:g} m and one loiter through each goal"
                               + (f" (and its twin at {tight_backup.speed:g} m/s, |e| <= "
                                  f"{tight_backup.error_radius:g} m/s)" if family and tight_backup else ""))
    if not family:
        return spec
    goals = goal_loiters(spec, backup=backup)
    twins = tight_twins(goals, tight_backup) if tight_backup is not None else ()
    return dataclasses.replace(spec, family=goals + twins)
