"""Backup families (issue #13): the map's ``family`` list, member certificates built in parallel, the family
file (one file, every member, refusals kept), its checks (tampering, another map or family), trust, verify."""

import dataclasses
import json
import zipfile

import numpy as np
import pytest

from followset.certificate import CertificateError, certify
from followset.family import (Family, certify_family, family_coverage, is_family_file, trusted_family,
                              verify_family)
from followset.paving import arrays_digest
from followset.mapspec import MAX_FAMILY, BackupMember, MapSpec, MapSpecError, goal_loiters, load_map

EPS, CELL = 0.2, 0.5
LOITER = {"type": "Loiter", "center": [12.0, 12.0], "radius": 5.0, "speed": 1.0}
FAM_MAP = {"schema": "followset.map/1", "name": "famtiny", "workspace": [[0.0, 24.0], [0.0, 24.0]],
           "obstacles": [{"name": "rock", "vertices": [[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]]}],
           "start": {"box": [[10.0, 14.0], [10.0, 14.0]], "heading_deg": [-30.0, 30.0], "speed": 1.0},
           "goals": [{"name": "g", "center": [12.0, 18.0], "radius": 2.0}],
           "field": LOITER, "backup": {"speed": 1.0, "error_radius": 0.03},
           "family": [
               {"name": "cw", "field": {**LOITER, "clockwise": True}},
               # crosses the rock: the certificate refuses it (code 5), the family keeps the others
               {"name": "through-rock", "field": {**LOITER, "center": [6.0, 6.0], "radius": 3.0}},
           ]}


def _spec(**changes) -> MapSpec:
    return MapSpec.from_dict({**FAM_MAP, **changes})


@pytest.fixture(scope="module")
def family():
    return certify_family(_spec(), eps=EPS, cell_size=CELL, workers=2, progress=False)


# ---------------------------------------------------------------- the map's family list
def test_members_are_maps_of_their_own_and_the_family_is_hashed():
    spec = _spec()
    names = [n for n, _ in spec.members()]
    assert names == ["main", "cw", "through-rock"]
    main, cw = spec.members()[0][1], spec.members()[1][1]
    assert main.family == () and main.name == "famtiny" and cw.name == "famtiny+cw"
    assert cw.field.clockwise and cw.backup == spec.backup          # backup defaults to the map's
    # a single certificate is made for member 0: listing members changes the map's hash, not member 0's
    plain = _spec(family=[])
    assert spec.content_hash() != plain.content_hash()
    assert spec.certificate_hash() == plain.certificate_hash() == main.content_hash() == plain.content_hash()
    assert "family" not in plain.to_dict()                          # maps without a family keep their hash
    again = MapSpec.from_dict(spec.to_dict())
    assert again.content_hash() == spec.content_hash() and len(again.family) == 2


@pytest.mark.parametrize("family, match", [
    ([{"name": "a b", "field": LOITER}], r"family\[0\]\.name: must use only letters"),
    ([{"name": "main", "field": LOITER}], r"family\[0\]\.name: 'main' is the map's own field"),
    ([{"name": "x", "field": LOITER}, {"name": "x", "field": LOITER}], r"family\[1\]\.name: 'x' is used twice"),
    ([{"name": "x", "field": {"type": "Loiter", "radius": -1.0}}], r"family\[0\]\.field: .*radius"),
    ([{"name": "x", "field": {"type": "Loiter", "radius": "5"}}], r"family\[0\]\.field\.radius"),
    ([{"name": "x"}], r"family\[0\].*field"),
    ([{"name": "x", "field": LOITER, "backup": {"speed": -2}}], r"speed"),
    ([{"name": "x", "field": LOITER, "colour": 1}], r"family\[0\].*colour"),
    ({"name": "x"}, r"family"),
    ([{"name": f"m{i}", "field": LOITER} for i in range(MAX_FAMILY + 1)], r"family"),
])
def test_a_malformed_family_is_refused_naming_the_entry(family, match):
    with pytest.raises(MapSpecError, match=match):
        _spec(family=family)


def test_goal_loiters_pass_through_every_goal_with_clearance():
    for name in ("paper", "harbor", "islands:3"):
        spec = load_map(name)
        members = goal_loiters(spec)
        assert members and len({m.name for m in members}) == len(members)
        for m in members:
            g = next(g for g in spec.goals if m.name == f"goal-{g.name}")
            # the circle passes through the goal's centre
            assert np.hypot(*(np.subtract(g.center, m.field.center))) == pytest.approx(m.field.radius, abs=2e-3)


# ---------------------------------------------------------------- certification
def test_family_members_certified_in_parallel_and_refusals_kept(family):
    spec = _spec()
    assert [m.name for m in family.members] == ["main", "cw", "through-rock"]
    main, cw, rock = family.members
    assert main.certified and cw.certified and not rock.certified
    assert "viable" in rock.reason or "cycle" in rock.reason
    # the same boxes as a serial build of the member map (determinism across processes; the manifests differ
    # only by their timings)
    solo = certify(spec.members()[1][1], eps=EPS, cell_size=CELL, progress=False)
    assert arrays_digest(solo.arrays()) == arrays_digest(cw.certificate.arrays())
    assert cw.certificate.manifest["map_sha256"] == spec.members()[1][1].content_hash()


def test_family_file_round_trip_and_verify(family, tmp_path):
    spec = _spec()
    path = family.save(tmp_path / "f.family")
    assert is_family_file(path) and not is_family_file(tmp_path / "missing")
    fam = Family.load(path, spec)
    assert [(m.name, m.certified) for m in fam.members] == [("main", True), ("cw", True), ("through-rock", False)]
    assert fam.members[2].reason == family.members[2].reason
    for a, b in zip(fam.certified, family.certified):
        assert a.certificate.content_digest() == b.certificate.content_digest()
    report = verify_family(fam, spec)
    assert report["certified"] == 2
    assert report["members"]["cw"]["status"] == "verified" and report["members"]["through-rock"]["status"] == "refused"


def _rewrite(path, out, edit):
    with zipfile.ZipFile(path) as zf:
        items = {n: zf.read(n) for n in zf.namelist()}
    edit(items)
    with zipfile.ZipFile(out, "w") as zf:
        for n, b in items.items():
            zf.writestr(n, b)
    return out


def _npy_json(obj) -> bytes:
    import io
    buf = io.BytesIO()
    np.save(buf, np.frombuffer(json.dumps(obj, sort_keys=True).encode(), np.uint8))
    return buf.getvalue()


def _load_npy_json(raw: bytes):
    import io
    return json.loads(bytes(np.load(io.BytesIO(raw))).decode())


def test_tampered_or_mismatched_family_files_are_refused(family, tmp_path):
    spec = _spec()
    path = family.save(tmp_path / "f.family")

    def flip_box(items):            # member cw's V grows: its arrays hash no longer matches
        import io
        a = np.load(io.BytesIO(items["m1.viable.npy"]))
        a[0, 0, 0] -= 1.0
        buf = io.BytesIO()
        np.save(buf, a)
        items["m1.viable.npy"] = buf.getvalue()

    def promote_refused(items):     # the refused member claimed certified, without a certificate
        man = _load_npy_json(items["family.npy"])
        man["members"][2]["status"] = "certified"
        items["family.npy"] = _npy_json(man)

    def swap_member(items):         # member 1 renamed: not the map's member 1
        man = _load_npy_json(items["family.npy"])
        man["members"][1]["name"] = "ccw-2"
        items["family.npy"] = _npy_json(man)

    def old_format(items):
        man = _load_npy_json(items["family.npy"])
        man["format"] = "followset.family/0"
        items["family.npy"] = _npy_json(man)

    for edit, code, match in ((flip_box, 4, "arrays were altered"), (promote_refused, 4, "missing"),
                              (swap_member, 3, "member 1"), (old_format, 4, "re-certify")):
        bad = _rewrite(path, tmp_path / f"{edit.__name__}.family", edit)
        with pytest.raises(CertificateError, match=match) as ei:
            Family.load(bad, spec)
        assert ei.value.code == code, edit.__name__
    # the family of another map (one member fewer): code 3, naming both
    other = _spec(family=FAM_MAP["family"][:1])
    with pytest.raises(CertificateError, match="not for map 'famtiny'") as ei:
        Family.load(path, other)
    assert ei.value.code == 3
    with pytest.raises(CertificateError):
        Family.load(tmp_path / "nothing.family", spec)


def test_trusted_family_verifies_once_then_trusts_the_record(family, tmp_path, monkeypatch):
    import followset.certificate as fc
    spec = _spec()
    path = family.save(tmp_path / "f.family")
    calls = []
    real = fc.verify_certificate
    monkeypatch.setattr(fc, "verify_certificate", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    monkeypatch.setattr(fc, "_BUILT_HERE", set())   # as in a new process: the file's content proves nothing
    cache = tmp_path / "cache"
    fam = trusted_family(str(path), spec, cache_dir=cache, eps=EPS, cell_size=CELL)
    assert len(calls) == 2 and [m.certified for m in fam.members] == [True, True, False]
    trusted_family(str(path), spec, cache_dir=cache, eps=EPS, cell_size=CELL)
    assert len(calls) == 2                   # trusted by the records made on the first use


def test_cached_family_is_reused_and_a_new_member_builds_alone(family, tmp_path, monkeypatch):
    """The cache holds one file per member under its own content hash: adding a member builds only that one."""
    import followset.family as ff
    spec = _spec(family=FAM_MAP["family"][:1])
    built = []
    real = ff._certify_member
    monkeypatch.setattr(ff, "_certify_member", lambda **kw: built.append(kw["spec_dict"]["name"]) or real(**kw))
    cache = tmp_path / "cache"
    f1 = certify_family(spec, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False)
    assert built == ["famtiny", "famtiny+cw"]
    f2 = certify_family(spec, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False)
    assert built == ["famtiny", "famtiny+cw"]          # both from the cache (trust records)
    assert [m.certificate.content_digest() for m in f1.members] == [m.certificate.content_digest() for m in f2.members]
    wider = dataclasses.replace(spec, family=spec.family + (BackupMember(
        "wide", dataclasses.replace(spec.field, radius=6.0), spec.backup),))
    certify_family(wider, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False)
    assert built[2:] == ["famtiny+wide"]


def test_a_refused_member_is_cached_and_not_retried_unless_its_record_fails(family, tmp_path, monkeypatch):
    """A refusal (code 5) is recorded beside the certificates under the user's key: the next build takes it
    from the cache; a record that does not verify (edited, or another key) is ignored and the member rebuilt."""
    import followset.family as ff
    from followset.trust import cached_refusal
    spec = _spec()
    content = {m.certificate.manifest["map_name"]: {"manifest": m.certificate.manifest,
                                                   "arrays": m.certificate.arrays()} for m in family.certified}
    reason = family.members[2].reason
    built = []

    def fake(spec_dict, eps, cell_size):        # the fixture's outcomes, counted
        built.append(spec_dict["name"])
        return content.get(spec_dict["name"]) or {"refused": reason}
    monkeypatch.setattr(ff, "_certify_member", fake)
    cache = tmp_path / "cache"
    f1 = certify_family(spec, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False)
    assert built == ["famtiny", "famtiny+cw", "famtiny+through-rock"] and not f1.members[2].certified
    rock = spec.members()[2][1]
    assert cached_refusal(rock, cache, EPS, CELL) == reason
    assert cached_refusal(rock, cache, EPS, 2 * CELL) is None           # other parameters: not this refusal
    f2 = certify_family(spec, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False)
    assert built == ["famtiny", "famtiny+cw", "famtiny+through-rock"]   # nothing rebuilt
    assert f2.members[2].reason == reason and not f2.members[2].certified
    (path,) = cache.glob("*.refused")
    rec = json.loads(path.read_text())
    path.write_text(json.dumps({**rec, "reason": "something else"}))       # an edited reason: the HMAC fails
    assert cached_refusal(rock, cache, EPS, CELL) is None
    certify_family(spec, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False)
    assert built[3:] == ["famtiny+through-rock"]                        # rebuilt, and recorded again
    assert cached_refusal(rock, cache, EPS, CELL) == reason
    (cache / "trust.key").unlink()                                      # another key: every record lapses
    assert cached_refusal(rock, cache, EPS, CELL) is None


def test_two_builders_of_one_family_build_it_once(family, tmp_path, monkeypatch):
    """certify_family holds the missing members' cache locks while it builds: a second caller (here a thread:
    flock excludes two open files of one process as it does two processes) waits, then takes the cache."""
    import threading
    import time as _time

    import followset.family as ff
    spec = _spec(family=FAM_MAP["family"][:1])
    content = {m.certificate.manifest["map_name"]: {"manifest": m.certificate.manifest,
                                                   "arrays": m.certificate.arrays()} for m in family.certified}
    built = []

    def fake(spec_dict, eps, cell_size):        # the fixture's certificates, slowly: the builders overlap
        built.append(spec_dict["name"])
        _time.sleep(0.3)
        return content[spec_dict["name"]]
    monkeypatch.setattr(ff, "_certify_member", fake)
    cache, out = tmp_path / "cache", []
    runs = [threading.Thread(target=lambda: out.append(certify_family(
        spec, EPS, CELL, workers=1, cache_dir=cache, use_cache=True, progress=False))) for _ in range(2)]
    for t in runs:
        t.start()
    for t in runs:
        t.join()
    assert sorted(built) == ["famtiny", "famtiny+cw"]           # each member built once, not once per caller
    assert len(out) == 2 and [m.certificate.content_digest() for m in out[0].members] == \
        [m.certificate.content_digest() for m in out[1].members]


def test_report_section_shows_every_member_and_the_coverage(family, tmp_path):
    from training.report import family_lines
    lines = family_lines(family, _spec(), tmp_path)
    text = "\n".join(lines)
    assert (tmp_path / "family.png").stat().st_size > 10_000 and "![backup family](family.png)" in text
    assert "| `main` | Loiter |" in text and "| `cw` | Loiter |" in text and "| `through-rock` | Loiter | refused |" in text
    rows = [ln for ln in lines if ln.startswith("| member 0 alone") or ln.startswith("| family (2 members)")]
    one, both = (float(r.split("|")[2].strip().rstrip("%")) for r in rows)
    assert 0 < one <= both <= 100


def test_coverage_of_the_union(family):
    spec = _spec()
    one = family_coverage([family.members[0].certificate.viable_cells], spec, resolution=0.5)
    both = family_coverage([m.certificate.viable_cells for m in family.certified], spec, resolution=0.5)
    assert 0 < one["covered_area"] <= both["covered_area"] <= both["free_area"]
    assert both["free_area"] == pytest.approx(24 * 24 - 9, abs=1.0)
    assert 0.0 <= both["goals"]["g"] <= 1.0 and both["goals"]["g"] >= one["goals"]["g"]
    # the union is at most the sum of the members and at least the largest
    assert max(both["per_member"]) <= both["covered_area"] <= sum(both["per_member"]) + 1e-9
    with pytest.raises(ValueError, match="resolution"):
        family_coverage([], spec, resolution=0.0)


# ---------------------------------------------------------------- the shield with a family
def _family_shield(family, tmp_path, **config):
    from trailer_env.env import TankTrailerEnv
    from trailer_env.shield import FollowSetShield
    # famtiny's members do not prove their tails (the switching rule is the subject): the explicit opt-in
    return FollowSetShield(TankTrailerEnv(map=_spec()), certificate=family,
                           config={"eps": EPS, "cell_size": CELL, "proved_only": False, **config},
                           cache_dir=tmp_path / "cache")


@pytest.mark.parametrize("policy", ["random", "adversarial"])
def test_shield_hands_over_only_on_accepted_steps_and_stays_safe(family, tmp_path, policy):
    """The switching rule (trailer_env.shield, "Backup families"): the member in use changes only on a step
    whose proposed action was accepted (its new plan verified), never on an override; every applied input is
    in the agent's set, the 64-substep re-integration of every step is clean, the env's cost stays 0."""
    import tests.test_shield_proof as tsp
    from trailer_env.policies import AdversarialPolicy, RandomPolicy
    env = _family_shield(family, tmp_path)
    assert [m.name for m in env.members] == ["main", "cw"]       # the refused member is left out
    pol = RandomPolicy(0) if policy == "random" else AdversarialPolicy(_spec(), seed=0)
    used, switches, overridden_switches = set(), 0, 0
    real_step = env.step

    def step(action):
        nonlocal switches, overridden_switches
        before = env.member.name
        out = real_step(action)
        sh = out[4]["shield"]
        assert sh["backup"] == env.member.name
        if sh["backup"] != before:
            switches += 1
            overridden_switches += bool(sh["intervened"])
        used.add(sh["backup"])
        assert sh["verified"] == env.members[[m.name for m in env.members].index(sh["backup"])].verified
        return out

    env.step = step
    cnt = tsp._episodes(env, pol, n_ep=3, steps=300, fine=64)
    tsp._assert_clean(cnt, f"family shield, {policy}")
    assert overridden_switches == 0
    assert switches == env.switches and switches > 0 and used == {"main", "cw"}, (switches, used)


def test_family_shield_accepts_starts_a_single_member_refuses(family, tmp_path):
    """A start driving clockwise 2 m outside the circle: the counter-clockwise backup (member 0 alone) does not
    bring it back into its error set within the horizon, the family's clockwise member does, and the shield
    starts with it. Both with the certified gains everywhere: with the default approach gains (A11 of
    trailer_env.shield) member 0 turns the robot around on this map by itself, from every such start."""
    from trailer_env.env import TankTrailerEnv
    from trailer_env.shield import FollowSetShield
    certified = {"approach_k1": None, "approach_k0": None}
    fam_env = _family_shield(family, tmp_path, **certified)
    solo = FollowSetShield(TankTrailerEnv(map=_spec()), certificate=family.members[0].certificate,
                           config={"eps": EPS, "cell_size": CELL, "proved_only": False, **certified},
                           cache_dir=tmp_path / "cache")
    assert [m.name for m in solo.members] == ["main"]
    found = 0
    for heading in np.linspace(-np.pi, np.pi, 24, endpoint=False):
        # at radius 7 m and angle `heading`, trailer and tank pointing clockwise around the centre
        y = np.array([12.0 + 7.0 * np.cos(heading), 12.0 + 7.0 * np.sin(heading)])
        x4 = heading - np.pi / 2
        tank = y + 1.0 * np.array([np.cos(x4), np.sin(x4)])
        s = np.array([tank[0], tank[1], x4, x4, 1.0, 0.0])
        st_solo, _ = solo.verify_backup(s)
        st_cw, _ = fam_env.verify_backup(s, member="cw")
        if st_solo != "verified" and st_cw == "verified":
            found += 1
            _, info = fam_env.reset(options={"state": s})
            assert info["shield"]["backup"] == "cw"
            with pytest.raises(ValueError, match="not a safe start"):
                solo.reset(options={"state": s})
            break
    assert found, "no clockwise start that only the clockwise member verifies"
    with pytest.raises(ValueError, match="'member'.*'main', 'cw'"):
        fam_env.verify_backup(s, member="nope")


def test_member_order_puts_proved_tails_first(family, tmp_path):
    """The documented order (reset, hand-overs): members whose tail is proved first, then family order."""
    env = _family_shield(family, tmp_path)
    assert env.member_order == [0, 1] and env._order() == [0, 1]
    m1 = env.members[1]
    env.members = (env.members[0], dataclasses.replace(m1, proof=dataclasses.replace(m1.proof, tail_proved=True)))
    assert env.member_order == [1, 0]
    for seed in range(5):                       # the proved member is tried first from the start
        env.reset(seed=seed)
        s = env.unwrapped.full_state
        assert env.member.name == ("cw" if env.verify_backup(s, "cw")[0] == "verified" else "main")


# ---------------------------------------------------------------- designing a family
def test_design_family_reports_what_it_chose_and_prefers_proved_members_when_asked(tmp_path):
    """design_family's greedy on famtiny with two candidates on one 7 m circle: at the map's backup (tail not
    proved, larger V) and a tight twin (0.9 m/s, |e| <= 0.01 m/s: proved, smaller V). The report's unions are
    recomputed here from the chosen members' certificates; with prefer_proved the proved twin comes first and
    the proved union grows from nothing (the map's own 5 m loiter proves no tail)."""
    from followset.envelope import Backup
    from followset.family import design_family
    from followset.fields import Loiter
    spec = _spec(family=[])
    circle = Loiter(center=(12.0, 12.0), radius=7.0, speed=1.0)
    loose = BackupMember("r7", circle, Backup(speed=1.0, error_radius=0.03))
    tight = BackupMember("r7-tight", circle, Backup(speed=0.9, error_radius=0.01))
    kw = dict(candidates=[loose, tight], eps=EPS, cell_size=CELL, workers=2, progress=False,
              cache_dir=tmp_path, use_cache=True, min_gain=0.0005, resolution=0.25)
    runs = {p: design_family(spec, prefer_proved=p, **kw) for p in (False, True)}
    for p, (designed, rep) in runs.items():
        cand = {c["name"]: c for c in rep["candidates"]}
        assert cand["r7-tight"]["tail_proved"] and not cand["r7"]["tail_proved"] and cand["r7"]["certified"]
        assert [m.name for m in designed.family] == rep["chosen"] and set(rep["chosen"]) <= {"r7", "r7-tight"}
        fam = certify_family(designed, EPS, CELL, workers=1, cache_dir=tmp_path, use_cache=True, progress=False)
        cells = [m.certificate.viable_cells for m in fam.members]
        proved = [m.certificate.viable_cells for m in fam.members if m.certificate.manifest["tail"]["proved"]]
        assert rep["after"]["coverage"] == pytest.approx(family_coverage(cells, spec)["coverage"])
        assert rep["after_proved"]["coverage"] == pytest.approx(family_coverage(proved, spec)["coverage"])
        assert rep["before_proved"]["coverage"] == 0.0 and rep["after"]["coverage"] >= rep["before"]["coverage"]
    assert runs[False][1]["chosen"][0] == "r7"                  # coverage alone: the larger V first
    assert runs[True][1]["chosen"][0] == "r7-tight" and runs[True][1]["after_proved"]["coverage"] > 0
    assert runs[True][1]["after_proved"]["coverage"] >= runs[False][1]["after_proved"]["coverage"]
    with pytest.raises(ValueError, match="'prefer_proved'"):
        design_family(spec, candidates=[], prefer_proved=1)
