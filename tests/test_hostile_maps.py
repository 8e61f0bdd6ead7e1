"""Map files are untrusted (issue #10): every bad value is a MapSpecError naming the file, the field and the value.

Each case was accepted silently, crashed with a foreign exception, or gave a
message that named neither the field nor the value before the loader's strict
checks (followset.jsoncheck); the fuzz tests hold the loader to "a MapSpec or a
MapSpecError, never anything else".
"""

import copy
import json
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from followset import jsoncheck
from followset.constraints import Obstacles, constraint_from_dict
from followset.mapspec import MAX_FILE_BYTES, MAX_GOALS, MapSpec, MapSpecError, load_map
from followset.robot import TankTrailer


def _paper() -> dict:
    return load_map("paper").to_dict()


def _with(path, value) -> dict:
    """The paper map with the value at ``path`` (a tuple of keys / indices) replaced."""
    d = _paper()
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return d


def _refused(d, *words) -> str:
    """The MapSpecError message of ``d`` (source 'm.json'); it must contain every word."""
    with pytest.raises(MapSpecError) as exc:
        MapSpec.from_dict(d, source="m.json")
    msg = str(exc.value)
    assert msg.startswith("map 'm.json': "), msg
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


# ---------------------------------------------------------------- the reported messages
@pytest.mark.parametrize("path, value, words", [
    # was: "field: '<=' not supported between instances of 'str' and 'int'"
    (("field", "mu"), "1", ["field.mu", "expected a number", "'1'"]),
    (("field", "mu"), True, ["field.mu", "expected a number", "True"]),
    (("field", "scale"), [0.1], ["field.scale", "expected a number"]),
    (("field", "speed"), 1e300, ["field.speed", "1e+300"]),
    (("field", "center"), ["0", 0], ["field.center[0]", "'0'"]),
    (("field", "center"), [0, 0, 0], ["field.center", "shape (2,)"]),
    (("field",), {"type": "Loiter", "clockwise": "no"}, ["field.clockwise", "true or false", "'no'"]),
    (("field",), {"type": "Loiter", "clockwise": 1}, ["field.clockwise", "true or false"]),
    (("field",), {"type": "Loiter", "radius": "10"}, ["field.radius", "'10'"]),
    (("field",), {"type": "Loiter", "gain": None}, ["field.gain", "None"]),
    (("field",), {"type": ["VanDerPol"]}, ["field.type", "expected a string"]),
    (("field",), {"mu": 1.0}, ["field.type", "missing"]),
    (("field",), [1, 2], ["field", "expected an object"]),
    (("field",), {"type": "SympyField", "psi1": 5}, ["field.psi1", "expected a string"]),
    # was: "robot: must be real number, not str"
    (("robot",), {"hitch": "one"}, ["robot: parameter 'hitch'", "'one'"]),
    (("robot",), {"hitch": True}, ["robot: parameter 'hitch'", "True"]),
    (("robot",), {"tank": [1.0, "wide"]}, ["robot: parameter 'tank'", "'wide'"]),
    (("robot",), {"trailer": [0.6]}, ["robot: parameter 'trailer'", "shape (2,)"]),
    (("robot",), {"tank": [1.0, -0.6]}, ["robot: parameter 'tank'", "-0.6"]),
    (("robot",), {"hitch": 1e9}, ["robot: parameter 'hitch'", "1000000000.0"]),
    (("robot",), None, ["robot: expected an object", "None"]),
    (("hitch_bound_deg",), True, ["hitch_bound_deg", "True"]),
    (("start", "speed"), "fast", ["start.speed", "'fast'"]),
    (("start", "speed"), 1e300, ["start.speed", "1e+300"]),
    (("start", "heading_deg"), [0, 1e300], ["start.heading_deg[1]", "1e+300"]),
    (("goals", 0, "radius"), True, ["goals[0].radius", "True"]),
    (("goals", 0, "radius"), 1e300, ["goals[0].radius", "1e+300"]),
    (("goals", 0, "name"), {"x": 1}, ["goals[0].name", "expected a string"]),
    (("obstacles", 0, "name"), 7, ["obstacles[0].name", "expected a string"]),
    (("name",), "x" * 10_000, ["name", "at most"]),
    (("description",), 3, ["description", "expected a string"]),
])
def test_bad_values_name_field_and_value(path, value, words):
    _refused(_with(path, value), *words)


def test_robot_list_is_not_reported_as_unknown_keys():
    # was: "robot: robot: unknown key(s) [1, 2]"
    msg = _refused(_with(("robot",), [1, 2]), "robot: expected an object", "[1, 2]")
    assert "robot: robot" not in msg and "unknown key" not in msg


def test_symmetric_bowtie_is_self_intersecting():
    # zero net area, but the cause is the crossing (was: "zero area")
    bowtie = [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]
    _refused(_with(("obstacles",), [bowtie]), "obstacles[0]", "self-intersecting", "edges 0 and 2 cross")
    # collinear vertices, no crossing: still "zero area"
    _refused(_with(("obstacles",), [[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]]), "obstacles[0]", "zero area")


@pytest.mark.parametrize("path, value, where, shown", [
    (("workspace",), [[True, 30.0], [-30.0, 30.0]], "workspace[0][0]", "True"),
    (("workspace",), [[-30.0, 30.0], [-30.0, True]], "workspace[1][1]", "True"),
    (("start", "box"), [[-22.0, -16.0], [False, 5.0]], "start.box[1][0]", "False"),
    (("goals", 0, "center"), [True, 0.0], "goals[0].center[0]", "True"),
    (("obstacles", 0, "vertices", 2), [True, 2.0], "obstacles[0].vertices[2][0]", "True"),
    (("obstacles",), [[[7.0, -3.0], [13.0, False], [14.0, 2.0]]], "obstacles[0][1][1]", "False"),
])
def test_booleans_are_not_coordinates(path, value, where, shown):
    # bool is an int subclass: np.asarray(..., float) took true as 1.0
    _refused(_with(path, value), where, "expected a number", shown)


@pytest.mark.parametrize("ws", [
    [[-1e20, 1e20], [-1e20, 1e20]], [[-1e300, 1e300], [-30.0, 30.0]], [[-30.0, 30.0], [-30.0, 1e7]],
    [[-30.0, 30.0], [-30.0, float("inf")]], [[-30.0, 30.0], [float("nan"), 30.0]],
    [[-30.0, 30.0], [-30.0, 10 ** 400]],     # a 400-digit integer: float() would overflow
])
def test_huge_workspace_refused_at_load(ws):
    msg = _refused(_with(("workspace",), ws), "workspace[")
    assert "1e+06" in msg


def test_workspace_must_have_positive_area():
    _refused(_with(("workspace",), [[0.0, 0.0], [0.0, 1.0]]), "workspace", "empty or inverted")


def test_huge_obstacle_coordinates_refused():
    _refused(_with(("obstacles",), [[[0.0, 0.0], [1e20, 0.0], [0.0, 1.0]]]), "obstacles[0][1][0]", "1e+20")


def test_counts_are_bounded():
    n = jsoncheck.MAX_POLYGON_VERTICES + 1
    ring = [[10 * math.cos(2 * math.pi * k / n), 10 * math.sin(2 * math.pi * k / n)] for k in range(n)]
    _refused(_with(("obstacles",), [ring]), "obstacles[0]", f"got {n}", "vertices")
    tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    _refused(_with(("obstacles",), [tri] * (jsoncheck.MAX_POLYGONS + 1)), "obstacles", "polygons")
    goal = {"center": [22.0, 0.0], "radius": 3.0}
    _refused(_with(("goals",), [goal] * (MAX_GOALS + 1)), "goals", "goal discs")


def test_total_vertex_budget():
    # MAX_POLYGONS polygons of MAX_POLYGON_VERTICES each would exceed the total budget
    per = jsoncheck.MAX_POLYGON_VERTICES
    k = jsoncheck.MAX_TOTAL_VERTICES // per + 1
    polys = []
    for i in range(k):
        cx = -25.0 + 3.0 * i
        polys.append([[cx + math.cos(2 * math.pi * j / per), math.sin(2 * math.pi * j / per)] for j in range(per)])
    _refused(_with(("obstacles",), polys), f"more than {jsoncheck.MAX_TOTAL_VERTICES} vertices in all")


def test_deeply_nested_dict_refused():
    deep = 0.0
    for _ in range(200):
        deep = [deep]
    _refused(_with(("field", "mu"), deep), f"nested deeper than {jsoncheck.MAX_DEPTH}")


def test_hostile_values_do_not_flood_the_message():
    msg = _refused(_with(("field", "mu"), "x" * 1_000_000), "field.mu")
    assert len(msg) < 300
    msg = _refused(_with(("robot",), {str(i): i for i in range(10_000)}), "unknown key")
    assert len(msg) < 1000


# ---------------------------------------------------------------- files
def _write(tmp_path, data: bytes, name="m.json") -> str:
    p = tmp_path / name
    p.write_bytes(data)
    return str(p)


def _load_refused(path, *words) -> str:
    with pytest.raises(MapSpecError) as exc:
        load_map(path)
    msg = str(exc.value)
    for w in (repr(path),) + words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


def test_binary_file(tmp_path):
    # was: UnicodeDecodeError without the file name
    p = _write(tmp_path, b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe")
    _load_refused(p, "not UTF-8", "0x89")


def test_non_utf8_text_file(tmp_path):
    text = json.dumps(_paper()).replace('"paper"', '"caf\u00e9"')
    p = _write(tmp_path, text.encode("latin-1"))
    _load_refused(p, "not UTF-8", "0xe9")


def test_empty_file(tmp_path):
    _load_refused(_write(tmp_path, b""), "the file is empty")
    _load_refused(_write(tmp_path, b"  \n\t ", "blank.json"), "the file is empty")


def test_json_array_instead_of_object(tmp_path):
    for data, kind in ((json.dumps([_paper()]).encode(), "list"), (b"42", "int")):
        p = _write(tmp_path, data)
        msg = _load_refused(p, "expected an object", kind)
        assert msg.startswith(f"map {p!r}: expected an object"), msg    # not "map 'm.json': : expected"


def test_deeply_nested_json_file(tmp_path):
    _load_refused(_write(tmp_path, b"[" * 100_000 + b"]" * 100_000), "nested")
    # nested within what the parser handles, beyond the map's depth limit
    _load_refused(_write(tmp_path, b'{"name": ' + b"[" * 50 + b"]" * 50 + b"}", "d.json"), "nested deeper")


def test_nan_and_huge_numbers_in_file(tmp_path):
    text = json.dumps(_paper()).replace('"mu": 1.0', '"mu": NaN')
    _load_refused(_write(tmp_path, text.encode()), "NaN")
    text = json.dumps(_paper()).replace('"mu": 1.0', '"mu": 1e999')
    _load_refused(_write(tmp_path, text.encode(), "inf.json"), "field.mu")
    text = json.dumps(_paper()).replace('"mu": 1.0', '"mu": ' + "9" * 5000)
    _load_refused(_write(tmp_path, text.encode(), "digits.json"), "invalid JSON")


def test_file_size_is_bounded(tmp_path):
    d = _paper()
    d["description"] = "x" * (MAX_FILE_BYTES + 10)
    _load_refused(_write(tmp_path, json.dumps(d).encode()), "larger than")


def test_folder_and_unreadable(tmp_path):
    _load_refused(str(tmp_path), "no such built-in map or file")


def test_valid_file_still_loads(tmp_path):
    p = tmp_path / "ok.json"
    load_map("harbor").to_json(p)
    assert load_map(str(p)) == load_map("harbor")
    assert not list(tmp_path.glob(".*.tmp"))     # the atomic write left no temporary file


# ---------------------------------------------------------------- shared readers
def test_robot_and_constraint_readers():
    with pytest.raises(ValueError, match=r"robot: parameter 'hitch': expected a number, got True"):
        TankTrailer.from_dict({"hitch": True})
    assert TankTrailer.from_dict({"hitch": 2, "tank": [1, 0.5]}) == TankTrailer(2.0, (1.0, 0.5))
    with pytest.raises(ValueError, match=r"constraint Workspace: bounds\[0\]\[0\]: expected a number, got True"):
        constraint_from_dict({"type": "Workspace", "bounds": [[True, 1], [0, 1]]})
    with pytest.raises(ValueError, match=r"constraint HitchAngle: max_deg: expected a number, got True"):
        constraint_from_dict({"type": "HitchAngle", "max_deg": True})
    with pytest.raises(ValueError, match=r"constraint: unknown type \['x'\]"):
        constraint_from_dict({"type": ["x"]})
    with pytest.raises(ValueError, match=r"constraint Obstacles: unknown key"):
        constraint_from_dict({"type": "Obstacles", "polys": []})
    tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    assert constraint_from_dict({"type": "Obstacles", "polygons": [tri]}) == Obstacles([tri])
    for c in load_map("harbor").constraints:
        assert constraint_from_dict(json.loads(json.dumps(c.to_dict()))).to_dict() == c.to_dict()


# ---------------------------------------------------------------- fuzz
_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12)


def _paths(x, prefix=()):
    """Every (path) to a value inside the map dict."""
    yield prefix
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, prefix + (i,))


_PAPER = _paper()
_PATHS = [p for p in _paths(_PAPER) if p]


def _numbers(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from _numbers(v)
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        yield x


def _has_bool(x) -> bool:
    if isinstance(x, bool):
        return True
    if isinstance(x, dict):
        return any(_has_bool(v) for v in x.values())
    if isinstance(x, list):
        return any(_has_bool(v) for v in x)
    return False


def _numeric(x) -> bool:
    """A number or (nested) lists of numbers: a coordinate, a size, a parameter."""
    if isinstance(x, list):
        return bool(x) and all(_numeric(v) for v in x)
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _accepts_or_refuses(d, must_refuse: bool = False):
    """A MapSpec within the documented bounds, or a MapSpecError naming the source; nothing else."""
    try:
        spec = MapSpec.from_dict(d, source="fuzz.json")
    except MapSpecError as exc:
        assert str(exc).startswith("map 'fuzz.json': ")
        return
    assert not must_refuse, f"accepted {d!r}"
    assert isinstance(spec, MapSpec)
    out = spec.to_dict()
    spec.content_hash()    # a loaded map serializes (finite numbers only)
    assert all(math.isfinite(v) and abs(v) <= jsoncheck.MAX_COORD for v in _numbers(out))
    assert isinstance(spec.name, str) and all(isinstance(n, str) for n in spec.obstacle_names)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_JSON)
def test_fuzz_random_json(value):
    _accepts_or_refuses(value)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_PATHS), st.booleans(), _JSON)
@example(path=("envelope", "max_speed"), drop=False, value=1000001)   # was accepted beyond MAX_COORD (found by CI)
@example(path=("backup", "speed"), drop=False, value=1e300)
def test_fuzz_mutated_map(path, drop, value):
    d = copy.deepcopy(_PAPER)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    original = cur[path[-1]]
    if drop:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    # a bool where a number (or numbers) stood is never a number (bool is an int for Python)
    _accepts_or_refuses(d, must_refuse=not drop and _numeric(original) and _has_bool(value))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=64) | _JSON.map(lambda v: json.dumps(v).encode()))
def test_fuzz_files(data):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "fuzz.json"
        p.write_bytes(data)
        try:
            load_map(str(p))
        except MapSpecError as exc:
            assert str(p) in str(exc)
