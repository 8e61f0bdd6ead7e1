"""Issue #10: the shield only uses certificates it has verified; verify checks every claim; the cache.

The genuine certificates are built once per session, in a *separate process* (as a
file received from someone else would be: this process did not compute them), for two
small maps: ``tiny:1`` (a Loiter field: the limit-cycle check runs) and
``tiny-sympy`` (the same field as formulas: no known cycle, the check says so).
"""

import json
import multiprocessing
import os
import re
import stat
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

import followset.certificate as fc
import followset.sivia
import followset.viability
import trailer_env  # noqa: F401
from followset.atomic import AtomicWriteError
from followset.certificate import Certificate, CertificateError, certify, verify, verify_certificate
from followset.mapspec import MapSpec
from followset.trust import TrustKeyError, TrustStore, cache_file_name, trusted_certificate
from trailer_env.env import TankTrailerEnv

from forgery import forge
from trailer_env.shield import FollowSetShield

EPS, CELL = 0.2, 0.5      # eps 0.4 leaves no robust viable set around the r = 5 m circle
#: the tiny map's backup does not prove its tail: the shield takes it on the explicit opt-in (trust is the subject)
SHIELD_CFG = {"eps": EPS, "cell_size": CELL, "proved_only": False}
_R2 = "((y1-12)**2+(y2-12)**2)"
BASE = {"schema": "followset.map/1", "workspace": [[0.0, 24.0], [0.0, 24.0]],
        "obstacles": [{"name": "rock", "vertices": [[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]]}],
        "hitch_bound_deg": 70.0, "robot": {"hitch": 1.0, "tank": [1.0, 0.6], "trailer": [0.6, 0.4]},
        "start": {"box": [[8.0, 16.0], [8.0, 16.0]], "heading_deg": [-30.0, 30.0], "speed": 1.0},
        "goals": [{"name": "g", "center": [12.0, 18.0], "radius": 2.0}]}
MAPS = {
    "tiny:1": {**BASE, "name": "tiny:1", "field": {"type": "Loiter", "center": [12.0, 12.0], "radius": 5.0,
                                                   "speed": 1.0, "gain": 1.0, "clockwise": False}},
    "tiny-sympy": {**BASE, "name": "tiny-sympy",
                   "field": {"type": "SympyField", "speed": 1.0,
                             "psi1": f"0.2*(-(y2-12) + (25-{_R2})/(25+{_R2})*(y1-12))",
                             "psi2": f"0.2*((y1-12) + (25-{_R2})/(25+{_R2})*(y2-12))"}},
}
PORTABLE = re.compile(r"[A-Za-z0-9._-]+")

_BUILD = """
import json, sys
from followset.certificate import certify
from followset.mapspec import MapSpec
certify(MapSpec.from_dict(json.loads(sys.argv[1])), eps={eps}, cell_size={cell}).save(sys.argv[2])
"""


@pytest.fixture(scope="session")
def genuine(tmp_path_factory):
    """{name: (spec, path)}: genuine certificates, built by other processes (in parallel)."""
    folder = tmp_path_factory.mktemp("genuine")
    procs, out = [], {}
    for name, d in MAPS.items():
        path = folder / (name.replace(":", "_") + ".cert")
        procs.append(subprocess.Popen([sys.executable, "-c", _BUILD.format(eps=EPS, cell=CELL), json.dumps(d),
                                       str(path)]))
        out[name] = (MapSpec.from_dict(d), path)
    assert [p.wait(timeout=600) for p in procs] == [0, 0]
    return out


@pytest.fixture()
def tiny(genuine):
    return genuine["tiny:1"]


def _whole_workspace_v(d, man):
    """The forgery of the issue: V replaced by the whole workspace, the metadata made consistent."""
    box = np.asarray(man["box"], float)
    d["viable"] = box[None].copy()
    man["viable"]["kept_cells"] = 1
    man["viable"]["area"] = float(np.prod(box[:, 1] - box[:, 0]))


@pytest.fixture()
def count_verify(monkeypatch):
    """Count verifications from scratch (trust calls followset.certificate.verify_certificate)."""
    calls = []
    real = fc.verify_certificate

    def counting(cert, spec, where=None):
        calls.append(where)
        return real(cert, spec, where)
    monkeypatch.setattr(fc, "verify_certificate", counting)
    return calls


@pytest.fixture()
def no_heavy_work(monkeypatch):
    """Make any re-evaluation (box classification, cell splitting, flow enclosures) fail the test: used where
    a manifest must be refused *before* anything is computed or allocated from it."""
    def forbidden(*a, **k):
        raise AssertionError("re-evaluation reached: the bound was not checked first")
    for mod, name in ((followset.sivia, "classify_boxes"), (followset.viability, "flow_enclosures"),
                      (followset.viability, "split_cells")):
        monkeypatch.setattr(mod, name, forbidden)


# ----------------------------------------------------------------- the three forgeries against the shield
def test_forged_file_by_path_is_refused_by_the_shield(tiny, tmp_path):
    spec, path = tiny
    forged = forge(path, tmp_path / "forged.cert", _whole_workspace_v)
    Certificate.load(forged, spec)                      # the hashes match: loading alone cannot tell
    with pytest.raises(CertificateError, match="not inside the INSIDE paving") as e:
        gym.make("TankTrailer-v0", map=spec, shield=SHIELD_CFG, certificate=str(forged),
                 shield_cache=str(tmp_path / "cache"))
    assert e.value.code == 5
    with pytest.raises(CertificateError) as e:
        FollowSetShield(TankTrailerEnv(map=spec), certificate=forged, config=SHIELD_CFG,
                        cache_dir=tmp_path / "cache")
    assert e.value.code == 5
    assert not list((tmp_path / "cache" / "trusted").glob("*.tag"))     # nothing recorded as trusted


def test_forged_file_planted_in_the_cache_is_not_used(tiny, tmp_path, monkeypatch, caplog):
    spec, path = tiny
    cache = tmp_path / "cache"
    cache.mkdir()
    planted = forge(path, cache / cache_file_name(spec, EPS, CELL), _whole_workspace_v)
    forged_digest = Certificate.load(planted, spec).content_digest()
    builds = []
    real = fc.certify
    monkeypatch.setattr(fc, "certify", lambda *a, **k: builds.append(a[0].name) or real(*a, **k))
    caplog.set_level("WARNING")
    env = FollowSetShield(TankTrailerEnv(map=spec), config=SHIELD_CFG, cache_dir=cache)
    assert builds == ["tiny:1"]                          # rebuilt, not used
    assert len(env.certificate.viable_cells) > 100
    assert not np.array_equal(env.certificate.viable_cells, np.asarray(spec.workspace, float)[None])
    warned = [r for r in caplog.records if r.levelname == "WARNING"]
    assert any("rejected" in r.getMessage() and "not inside the INSIDE paving" in r.getMessage() for r in warned)
    assert Certificate.load(planted, spec).content_digest() != forged_digest   # replaced by the rebuild


def test_certificate_object_modified_after_loading_is_refused(tiny, tmp_path, count_verify):
    spec, path = tiny
    cache = tmp_path / "cache"
    cert = Certificate.load(path, spec)
    cert.viable_cells = np.asarray(spec.workspace, float)[None].copy()
    with pytest.raises(CertificateError, match="arrays were altered") as e:
        FollowSetShield(TankTrailerEnv(map=spec), certificate=cert, config=SHIELD_CFG, cache_dir=cache)
    assert e.value.code == 4
    # a forger who also fixes the manifest (drops the stale hashes, consistent counts): re-evaluation refuses
    for k in ("arrays_sha256", "manifest_sha256"):
        cert.manifest.pop(k)
    cert.manifest["viable"].update(kept_cells=1, area=float(np.prod(np.ptp(np.asarray(spec.workspace), axis=1))))
    with pytest.raises(CertificateError, match="not inside the INSIDE paving") as e:
        FollowSetShield(TankTrailerEnv(map=spec), certificate=cert, config=SHIELD_CFG, cache_dir=cache)
    assert e.value.code == 5 and len(count_verify) == 1


def test_shield_keeps_its_own_copy_of_a_certificate_object(tiny, tmp_path):
    spec, path = tiny
    cert = Certificate.load(path, spec)
    env = FollowSetShield(TankTrailerEnv(map=spec), certificate=cert, config=SHIELD_CFG, cache_dir=tmp_path)
    before = env.certificate.viable_cells.copy()
    cert.viable_cells[:] = 0.0                               # mutating the caller's object afterwards ...
    np.testing.assert_array_equal(env.certificate.viable_cells, before)   # ... does not reach the shield


def test_genuine_file_is_verified_once_then_trusted(tiny, tmp_path, count_verify, caplog):
    spec, path = tiny
    cache = tmp_path / "cache"
    env = gym.make("TankTrailer-v0", map=spec, shield=SHIELD_CFG, certificate=str(path), shield_cache=str(cache))
    assert len(count_verify) == 1
    assert isinstance(env.unwrapped, TankTrailerEnv) and len(list((cache / "trusted").glob("*.tag"))) == 1
    caplog.set_level("INFO", logger="followset.trust")
    FollowSetShield(TankTrailerEnv(map=spec), certificate=path, config=SHIELD_CFG, cache_dir=cache)
    assert len(count_verify) == 1                            # second use: the trust record, no re-verification
    assert any("trusted (record" in r.getMessage() for r in caplog.records)
    # the same content as an object (loaded anew) is trusted by the same record
    trusted_certificate(Certificate.load(path, spec), spec, cache)
    assert len(count_verify) == 1


def test_certificate_built_in_this_process_needs_no_verification(genuine, tmp_path, count_verify):
    spec, _ = genuine["tiny:1"]
    cert = certify(spec, eps=EPS, cell_size=CELL)
    got = trusted_certificate(cert, spec, tmp_path)
    assert count_verify == [] and got is not cert and got.content_digest() == cert.content_digest()
    cert.viable_cells = cert.viable_cells[:-1]               # changed: no longer what we computed
    with pytest.raises(CertificateError) as e:
        trusted_certificate(cert, spec, tmp_path)
    assert e.value.code == 4 and len(count_verify) == 0      # counts no longer match: refused before re-evaluation


# ----------------------------------------------------------------- verify checks every claim
def test_inverted_box_over_the_obstacle_is_refused(tiny, tmp_path):
    spec, path = tiny
    from followset.cli import main

    def inverted(d, man):     # lo > hi, spanning the rock [2, 5]² (the old re-evaluation said INSIDE)
        d["inside"] = np.concatenate([d["inside"], [[[5.5, 1.5], [5.5, 1.5]]]])
    bad = forge(path, tmp_path / "inverted.cert", inverted)
    with pytest.raises(CertificateError, match=r"inside\[\d+\] = \[\[5.5, 1.5\], \[5.5, 1.5\]\] has lo >= hi") as e:
        verify(bad, spec)
    assert e.value.code == 4
    spec.to_json(tmp_path / "tiny.json")
    assert main(["verify", str(bad), "--map", str(tmp_path / "tiny.json")]) == 4


def test_forged_cycle_claims_are_refused(genuine, tmp_path):
    spec, path = genuine["tiny-sympy"]
    assert Certificate.load(path, spec).manifest["cycle"]["checked"] is False      # no known cycle: honest
    forged = forge(path, tmp_path / "cycle.cert",
                    lambda d, man: man.update(cycle={"checked": True, "inside_V": True}))
    with pytest.raises(CertificateError, match="limit cycle check") as e:
        verify(forged, spec)
    assert e.value.code == 5
    spec, path = genuine["tiny:1"]
    assert Certificate.load(path, spec).manifest["cycle"]["inside_V"] is True
    forged = forge(path, tmp_path / "cycle2.cert", lambda d, man: man["cycle"].update(inside_V=False))
    with pytest.raises(CertificateError, match="limit cycle check") as e:
        verify(forged, spec)
    assert e.value.code == 5


def test_empty_viable_set_is_refused(tiny, tmp_path):
    spec, path = tiny

    def empty(d, man):
        d["viable"] = np.zeros((0, 2, 2))
        man["viable"].update(kept_cells=0, area=0.0)
    with pytest.raises(CertificateError, match="V is empty") as e:
        verify(forge(path, tmp_path / "empty.cert", empty), spec)
    assert e.value.code == 5


@pytest.mark.parametrize("edit, code, named", [
    (lambda d, man: man["viable"].update(kept_cells=man["viable"]["kept_cells"] + 1), 4, "viable.kept_cells"),
    (lambda d, man: man["viable"].update(area=2 * man["viable"]["area"]), 4, "viable.area"),
    (lambda d, man: man.update(eps=0.1), 4, "eps"),                 # the undecided boxes are wider
    (lambda d, man: man["paving_stats"].update(boxes_evaluated=3), 4, "boxes_evaluated"),
    (lambda d, man: man["viable"].update(candidate_cells=man["viable"]["candidate_cells"] + 7), 5,
     "candidate_cells"),
    (lambda d, man: man["viable"].update(raster=[32, 32]), 5, "viable.raster"),
    (lambda d, man: d.update(outside=d["outside"][1:]), 4, "cover"),        # a box missing from the paving
    (lambda d, man: man.update(box=[[0.0, 30.0], [0.0, 24.0]]), 3, "box"),
    (lambda d, man: man.update(format="followset.certificate/0"), 4, "format"),
    (lambda d, man: man.update(comment="trust me"), 4, "comment"),
], ids=["kept_cells", "area", "eps", "boxes_evaluated", "candidates", "raster", "partition", "box", "format",
        "unknown_key"])
def test_inconsistent_metadata_is_refused(tiny, tmp_path, edit, code, named):
    spec, path = tiny
    with pytest.raises(CertificateError) as e:
        verify(forge(path, tmp_path / "meta.cert", edit), spec)
    assert e.value.code == code and named in str(e.value)


def _set(key, value):
    def edit(d, man):
        *parents, last = key.split(".")
        node = man
        for p in parents:
            node = node[p]
        if value is KeyError:
            del node[last]
        else:
            node[last] = value
    return edit


@pytest.mark.parametrize("key, value", [
    ("viable.cell_size", 1e-9), ("viable.horizon", 1e6), ("viable.order", 60), ("viable.order", 0),
    ("viable.order", 1), ("viable.order", "x"), ("viable.order", True), ("viable.dt", 0), ("viable.dt", 1e-7),
    ("viable.horizon", float("inf")), ("viable.horizon", float("nan")), ("eps", 1e-9), ("eps", -0.4),
    ("viable.raster", [10 ** 6, 10 ** 6]), ("viable.dt", KeyError), ("eps", KeyError), ("cycle", KeyError),
    ("viable", [])])
def test_manifest_bounds_are_checked_before_any_work(tiny, tmp_path, no_heavy_work, key, value):
    spec, path = tiny
    bad = forge(path, tmp_path / "bounds.cert", _set(key, value))
    with pytest.raises(CertificateError) as e:
        verify(bad, spec)
    assert e.value.code == 4
    msg = str(e.value)
    assert key in msg, msg
    if value is KeyError:
        assert "missing" in msg


def test_huge_array_shape_is_refused_from_its_header(tiny, tmp_path):
    """A header claiming 10⁹ boxes: refused before anything of that size is allocated."""
    spec, path = tiny
    bad = tmp_path / "huge.cert"
    import io
    import zipfile
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (10 ** 9, 2, 2)})
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.namelist():
            data = src.read(item)
            dst.writestr(item, header.getvalue() + b"\0" * 64
                         if item == "viable.npy" else data)
    with pytest.raises(CertificateError, match="1000000000") as e:
        Certificate.load(bad, spec)
    assert e.value.code == 4


def test_verify_certificate_works_on_objects(tiny):
    spec, path = tiny
    cert = Certificate.load(path, spec)
    report = verify_certificate(cert, spec)
    assert report["valid"] and report["viable_cells"] == len(cert.viable_cells) and report["cycle_inside_V"]
    cert.paving.inside = cert.paving.inside[1:]           # a box missing: no longer what the hashes say
    with pytest.raises(CertificateError) as e:
        verify_certificate(cert, spec)
    assert e.value.code == 4


# ----------------------------------------------------------------- trust key and records
def test_trust_key_is_private_and_checked(tmp_path):
    store = TrustStore(tmp_path / "c")
    assert len(store.key()) == 32
    st = os.stat(store.key_path)
    assert stat.S_IMODE(st.st_mode) == 0o600 and st.st_size == 32
    os.chmod(store.key_path, 0o644)
    with pytest.raises(TrustKeyError, match=r"mode 0644 gives group/others access; run 'chmod 600"):
        TrustStore(tmp_path / "c").key()
    os.chmod(store.key_path, 0o600)
    store.key_path.write_bytes(b"short")
    with pytest.raises(TrustKeyError, match="5 bytes, expected 32"):
        TrustStore(tmp_path / "c").key()
    assert not [p for p in (tmp_path / "c").iterdir() if p.name.endswith(".tmp")]


def test_record_from_another_key_is_not_accepted(tiny, tmp_path, count_verify):
    spec, path = tiny
    a, b = tmp_path / "a", tmp_path / "b"
    trusted_certificate(path, spec, a)
    assert len(count_verify) == 1
    (b / "trusted").mkdir(parents=True)
    for tag in (a / "trusted").glob("*.tag"):
        (b / "trusted" / tag.name).write_bytes(tag.read_bytes())            # copied record, other key
    digest = Certificate.load(path, spec).content_digest()
    assert TrustStore(a).is_trusted(digest, spec.content_hash())
    assert not TrustStore(b).is_trusted(digest, spec.content_hash())
    trusted_certificate(path, spec, b)
    assert len(count_verify) == 2                                           # verified again from scratch
    assert not TrustStore(a).is_trusted(digest, "0" * 64)                   # a record is for one map


def test_editing_a_trusted_file_invalidates_its_trust(tiny, tmp_path, count_verify):
    spec, path = tiny
    cache = tmp_path / "cache"
    trusted_certificate(path, spec, cache)
    trusted_certificate(path, spec, cache)
    assert len(count_verify) == 1
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01                                               # one byte, no rehash
    (tmp_path / "byte.cert").write_bytes(bytes(raw))
    with pytest.raises(CertificateError) as e:
        trusted_certificate(tmp_path / "byte.cert", spec, cache)
    assert e.value.code == 4
    # an edit with hashes recomputed (here: a harmless field) is new content: verified again, not trusted
    edited = forge(path, tmp_path / "edited.cert", lambda d, man: man.update(seconds=man["seconds"] + 1))
    trusted_certificate(edited, spec, cache)
    assert len(count_verify) == 2


# ----------------------------------------------------------------- the cache
def _build_in_worker(cache, genuine_path, spec_dict, marks):
    """Child process: a cache lookup whose 'build' leaves a marker (and takes a while)."""
    spec = MapSpec.from_dict(spec_dict)

    def slow_build(map_spec, **kw):
        (marks / f"build-{os.getpid()}").write_text("")
        time.sleep(1.0)                                      # widen the window for a race
        return Certificate.load(genuine_path, map_spec)
    fc.certify = slow_build
    cert = trusted_certificate(None, spec, cache, EPS, CELL, progress=False)
    (marks / f"digest-{os.getpid()}").write_text(cert.content_digest())


def test_concurrent_builders_build_once(tiny, tmp_path):
    spec, path = tiny
    cache, marks = tmp_path / "cache", tmp_path / "marks"
    marks.mkdir()
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_build_in_worker, args=(cache, path, MAPS["tiny:1"], marks)) for _ in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=300)
    assert [p.exitcode for p in procs] == [0, 0, 0]
    assert len(list(marks.glob("build-*"))) == 1
    digests = {f.read_text() for f in marks.glob("digest-*")}
    assert len(digests) == 1 and len(list(marks.glob("digest-*"))) == 3
    names = [p.name for p in cache.iterdir()]
    assert all(PORTABLE.fullmatch(n) for n in names), names
    assert not [n for n in names if "tmp" in n]


def test_cache_file_names_are_portable(genuine):
    from followset.mapspec import load_map
    spec, _ = genuine["tiny:1"]
    name = cache_file_name(spec, 0.1, 0.5)
    assert PORTABLE.fullmatch(name) and name.startswith("tiny_1-") and spec.content_hash()[:16] in name
    islands = cache_file_name(load_map("islands:3"), 0.1, 0.5)
    assert islands.startswith("islands_3-") and PORTABLE.fullmatch(islands)


def test_wrong_file_types_fail_before_building(tiny, tmp_path, monkeypatch):
    spec, _ = tiny
    monkeypatch.setattr(fc, "certify", lambda *a, **k: pytest.fail("built before checking the cache's paths"))
    cache = tmp_path / "cache"
    (cache / cache_file_name(spec, EPS, CELL)).mkdir(parents=True)           # a folder where the file goes
    with pytest.raises(OSError, match="it is a folder") as e:
        trusted_certificate(None, spec, cache, EPS, CELL)
    assert cache_file_name(spec, EPS, CELL) in str(e.value)
    afile = tmp_path / "afile"
    afile.write_text("not a folder")                                          # a file where the cache goes
    with pytest.raises(OSError, match="is a file, not a folder") as e:
        FollowSetShield(TankTrailerEnv(map=spec), config=SHIELD_CFG, cache_dir=afile)
    assert str(afile) in str(e.value)


def test_failed_cache_write_leaves_no_temp_files(tiny, tmp_path, monkeypatch):
    spec, path = tiny
    cache = tmp_path / "cache"
    monkeypatch.setattr(fc, "certify", lambda map_spec, **k: Certificate.load(path, map_spec))

    def disk_full(fh, **arrays):
        fh.write(b"PK partial")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(fc.np, "savez_compressed", disk_full)
    with pytest.raises(AtomicWriteError, match="No space left"):
        trusted_certificate(None, spec, cache, EPS, CELL)
    left = [p.name for p in cache.iterdir() if p.is_file()]
    assert not [n for n in left if n.endswith(".cert") or "tmp" in n], left


def test_cached_certificate_is_trusted_on_reuse(tiny, tmp_path, monkeypatch, count_verify):
    spec, path = tiny
    monkeypatch.setattr(fc, "certify", lambda map_spec, **k: Certificate.load(path, map_spec))
    c1 = fc.cached_certificate(spec, tmp_path, EPS, CELL, progress=False)
    c2 = fc.cached_certificate(spec, tmp_path, EPS, CELL, progress=False)
    assert c1.content_digest() == c2.content_digest() and count_verify == []
    # the trust record removed: the cached file is verified from scratch (with a WARNING), not rebuilt
    for tag in (tmp_path / "trusted").glob("*.tag"):
        tag.unlink()
    fc.cached_certificate(spec, tmp_path, EPS, CELL, progress=False)
    assert len(count_verify) == 1
