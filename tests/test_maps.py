"""followset.mapspec: schema, built-ins, validation errors, content hash, island generator."""

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

from followset import HitchAngle, Obstacles, VanDerPol, Workspace
from followset.maps import PAPER_OBSTACLE, PAPER_WORKSPACE
from followset.mapspec import (MapSpec, MapSpecError, builtin_map_names, generate_islands, load_map)


def test_builtins_listed_and_load():
    names = builtin_map_names()
    assert {"paper", "harbor", "islands"} <= set(names)
    for n in names:
        m = load_map(n)
        assert isinstance(m, MapSpec) and m.goals and m.obstacles is not None


def test_paper_map_is_followsets_paper_problem():
    m = load_map("paper")
    assert m.workspace == PAPER_WORKSPACE
    assert len(m.obstacles) == 1
    # same polygon (validate_polygon may re-orient; compare as vertex sets in cyclic order)
    assert {tuple(v) for v in m.obstacles[0].tolist()} == set(PAPER_OBSTACLE)
    assert isinstance(m.field, VanDerPol) and m.field.mu == 1.0 and m.field.scale == 0.1
    assert m.hitch == 1.0 and m.hitch_bound_deg == 70.0
    # realistic speeds: within the env speed cap (3 m/s) on the limit cycle
    y, h, speeds = np.array([20.0, 0.0]), 0.05, []
    for _ in range(int(2 * m.field.period / h)):
        k1 = m.field(y); k2 = m.field(y + h / 2 * k1); k3 = m.field(y + h / 2 * k2); k4 = m.field(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        speeds.append(np.linalg.norm(m.field(y)))
    assert 1.5 < max(speeds) < 3.0


def test_harbor_has_quays_and_boats():
    m = load_map("harbor")
    assert len(m.obstacles) >= 5
    names = " ".join(m.obstacle_names)
    assert "quay" in names and "boat" in names


@pytest.mark.parametrize("name", ["paper", "harbor", "islands:5"])
def test_goals_and_start_are_free(name):
    """Goal centres and the start box centre lie outside every obstacle."""
    from shapely.geometry import Point, Polygon
    m = load_map(name)
    polys = [Polygon(p) for p in m.obstacles]
    (x0, x1), (y0, y1) = m.start.box
    pts = [g.center for g in m.goals] + [((x0 + x1) / 2, (y0 + y1) / 2)]
    for p in pts:
        assert all(poly.distance(Point(p)) > 1.0 for poly in polys), (name, p)


def test_roundtrip_and_content_hash(tmp_path):
    m = load_map("harbor")
    d = m.to_dict()
    m2 = MapSpec.from_dict(json.loads(json.dumps(d)))
    assert m2.content_hash() == m.content_hash() and m2 == m
    path = tmp_path / "mine.json"
    m.to_json(path)
    assert load_map(str(path)).content_hash() == m.content_hash()
    # the name is a label: not part of the content hash
    d2 = copy.deepcopy(d)
    d2["name"] = "renamed"
    assert MapSpec.from_dict(d2).content_hash() == m.content_hash()
    # any number is
    d3 = copy.deepcopy(d)
    d3["obstacles"][2]["vertices"][0][0] += 0.25
    assert MapSpec.from_dict(d3).content_hash() != m.content_hash()
    d4 = copy.deepcopy(d)
    d4["field"]["speed"] = 2.0
    assert MapSpec.from_dict(d4).content_hash() != m.content_hash()
    assert len(m.content_hash()) == 64


def test_constraints_and_problem():
    m = load_map("paper")
    kinds = {type(c) for c in m.constraints}
    assert kinds == {Obstacles, Workspace, HitchAngle}
    p = m.problem()
    assert p["box"] == m.workspace and p["field"] is m.field and p["robot"] is m.robot


def test_islands_seeded():
    a, b, c = generate_islands(1), generate_islands(1), generate_islands(2)
    assert a.content_hash() == b.content_hash()
    assert a.content_hash() != c.content_hash()
    assert len(a.obstacles) == 7
    assert load_map("islands:1").content_hash() == a.content_hash()
    # islands do not overlap each other
    from shapely.geometry import Polygon
    polys = [Polygon(p) for p in a.obstacles]
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert not polys[i].intersects(polys[j])
    # the backup field's circle stays clear of the islands by more than the robot's reach
    from shapely.geometry import Point
    ring = Point(a.field.center).buffer(a.field.radius, 256).exterior
    assert min(p.distance(ring) for p in polys) > a.robot.bounding_radius
    with pytest.raises(ValueError, match="seed"):
        generate_islands("x")


def test_islands_goal_loiters_come_with_their_proved_twins():
    """Each goal's loiter at the map's backup and its ``-tight`` twin: the same circle at ISLANDS_TIGHT_BACKUP
    (where its tail is proved: tests/test_tail_proof.py), after all the goal loiters."""
    from followset.mapspec import ISLANDS_BACKUP, ISLANDS_TIGHT_BACKUP, Backup
    spec = generate_islands(3)
    goals = [f"goal-{g.name}" for g in spec.goals]
    assert [m.name for m in spec.family] == goals + [f"{n}-tight" for n in goals]
    by = {m.name: m for m in spec.family}
    for n in goals:
        assert by[f"{n}-tight"].field.to_dict() == by[n].field.to_dict()
        assert by[n].backup == ISLANDS_BACKUP and by[f"{n}-tight"].backup == ISLANDS_TIGHT_BACKUP
    assert MapSpec.from_dict(spec.to_dict()).content_hash() == spec.content_hash()
    assert [m.name for m in generate_islands(3, tight_backup=None).family] == goals
    other = generate_islands(3, tight_backup=Backup(speed=0.8, error_radius=0.01))
    assert other.family[3].backup.speed == 0.8 and other.content_hash() != spec.content_hash()
    assert generate_islands(3, family=False).family == ()
    with pytest.raises(ValueError, match="'tight_backup'"):
        generate_islands(3, tight_backup=0.9)


def _paper():
    return load_map("paper").to_dict()


def _set(d, path, value):
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if value is _DEL:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


_DEL = object()


@pytest.mark.parametrize("path, value, match", [
    (("workspace",), _DEL, r"workspace: missing required field"),
    (("workspace",), [[0, 1], [2, 1]], r"workspace: empty or inverted"),
    (("workspace",), "big", r"workspace: expected numbers"),
    (("obstacles",), [[[0, 0], [3, 2], [3, 0], [0, 1]]], r"obstacles\[0\]: self-intersecting"),
    (("obstacles",), [[[0, 0], [1, 1]]], r"obstacles\[0\]: a polygon needs at least 3"),
    (("obstacles",), [[[0, 0], [100, 0], [0, 1]]], r"obstacles\[0\]: polygon leaves the workspace"),
    (("obstacles",), [{"verts": [[0, 0], [1, 0], [0, 1]]}], r"obstacles\[0\]: unknown key"),
    (("goals",), [], r"goals: expected a non-empty list"),
    (("goals", 0, "radius"), -1.0, r"goals\[0\].radius: must be a finite radius"),
    (("goals", 1, "center"), [100.0, 0.0], r"goals\[1\].center: must lie inside"),
    (("start", "box"), [[-40, 0], [0, 1]], r"start.box: must lie inside"),
    (("start", "heading_deg"), [30, -30], r"start.heading_deg: need lo <= hi"),
    (("start", "speed"), 0.0, r"start.speed"),
    (("hitch_bound_deg",), 95, r"hitch_bound_deg: must be a number in \(0, 90\)"),
    (("field",), {"type": "Spiral"}, r"field: .*unknown type 'Spiral'"),
    (("field", "mu"), -1.0, r"field: .*'mu' must be > 0"),
    (("robot",), {"hitch": -1.0}, r"robot: .*'hitch'"),
    (("schema",), "followset.map/9", r"schema: expected"),
    (("colour",), "red", r"unknown key\(s\) \['colour'\]"),
])
def test_bad_maps_name_the_field(path, value, match):
    d = _set(_paper(), path, value)
    with pytest.raises(MapSpecError, match=match):
        MapSpec.from_dict(d, source="bad.json")
    with pytest.raises(MapSpecError, match=r"map 'bad.json'"):
        MapSpec.from_dict(d, source="bad.json")


def test_bad_files(tmp_path):
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(MapSpecError, match="invalid JSON"):
        load_map(str(p))
    with pytest.raises(MapSpecError, match="no such built-in map or file"):
        load_map(str(tmp_path / "missing.json"))
    with pytest.raises(MapSpecError, match="islands seed must be an integer"):
        load_map("islands:abc")
    with pytest.raises(MapSpecError, match="expected a name"):
        load_map(3.5)


def test_mapspec_is_pure():
    code = ("import sys, followset, followset.mapspec, followset.model, followset.controller; "
            "bad = [m for m in ('gymnasium', 'pymunk') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
