"""Certificates: build, verify from scratch, and reject anything altered or mismatched."""

import json

import numpy as np
import pytest

from followset.certificate import Certificate, CertificateError, certify, verify
from followset.cli import main
from followset.mapspec import load_map

from forgery import forge


@pytest.fixture(scope="module")
def paper_cert(tmp_path_factory):
    spec = load_map("paper")
    cert = certify(spec, eps=0.1, cell_size=0.5)
    path = tmp_path_factory.mktemp("cert") / "paper.cert"
    cert.save(path)
    return spec, cert, path


def test_certificate_contents_and_verification(paper_cert):
    spec, cert, path = paper_cert
    m = cert.manifest
    assert m["map_sha256"] == spec.certificate_hash()
    assert m["cycle"]["checked"] and m["cycle"]["inside_V"]
    assert m["viable"]["area"] > 1000 and len(cert.viable_cells) == m["viable"]["kept_cells"]
    assert {"followset_version", "numpy_version", "robot", "field", "constraints", "eps"} <= set(m)
    report = verify(path, spec)
    assert report["valid"] and report["viable_cells"] == len(cert.viable_cells)
    loaded = Certificate.load(path, spec)
    assert np.array_equal(loaded.paving.inside, cert.paving.inside)
    assert loaded.viable.contains(cert.viable_cells.mean(axis=2)).all()


def test_widened_box_is_rejected(paper_cert, tmp_path):
    spec, _, path = paper_cert

    def widen(d, man):
        d["inside"][0, 0, 1] += 0.01
    bad = forge(path, tmp_path / "widened.cert", widen, rehash=False)
    with pytest.raises(CertificateError, match="arrays were altered") as e:
        verify(bad, spec)
    assert e.value.code == 4


def test_manifest_byte_change_is_rejected(paper_cert, tmp_path):
    spec, _, path = paper_cert
    with np.load(path, allow_pickle=False) as data:
        d = {k: data[k].copy() for k in data.files}
    raw = bytearray(bytes(d["manifest"]))
    i = raw.index(b'"eps": ') + len(b'"eps": ')
    raw[i] = ord("9") if raw[i] != ord("9") else ord("8")   # one byte of the manifest
    d["manifest"] = np.frombuffer(bytes(raw), np.uint8)
    bad = tmp_path / "byte.cert"
    with open(bad, "wb") as fh:
        np.savez(fh, **d)
    with pytest.raises(CertificateError, match="manifest was altered") as e:
        verify(bad, spec)
    assert e.value.code == 4


def test_other_map_is_rejected_naming_what_differs(paper_cert):
    _, _, path = paper_cert
    with pytest.raises(CertificateError, match="map content hash") as e:
        verify(path, load_map("harbor"))
    assert e.value.code == 3 and "field" in str(e.value)


def test_rehashed_forgeries_fail_the_re_evaluation(paper_cert, tmp_path):
    """Hashes recomputed by a forger: the from-scratch re-evaluation still rejects."""
    spec, cert, path = paper_cert

    def inside_over_obstacle(d, man):
        # an OUTSIDE box in the obstacle relabelled INSIDE: the paving stays a partition of the box
        out = d["outside"]
        at = (out[:, 0, 0] <= 10) & (10 <= out[:, 0, 1]) & (out[:, 1, 0] <= 0) & (0 <= out[:, 1, 1])
        k = int(np.nonzero(at)[0][0])
        d["inside"] = np.concatenate([d["inside"], out[k:k + 1]])
        d["outside"] = np.delete(out, k, axis=0)
    bad = forge(path, tmp_path / "forged_inside.cert", inside_over_obstacle, rehash=True)
    with pytest.raises(CertificateError, match="not proven safe") as e:
        verify(bad, spec)
    assert e.value.code == 5

    def viable_next_to_wall(d, man):
        # an INSIDE cell near the top wall, where the flow heads for the wall band: not viable
        cells = d["viable"]
        top = cells[np.argmax(cells[:, 1, 1])]
        d["viable"] = np.concatenate([cells, [top + np.array([[0.0, 0.0], [0.5, 0.5]])]])
        man["viable"]["kept_cells"] += 1            # the metadata kept consistent, as a forger would
        man["viable"]["area"] += float(np.prod(top[:, 1] - top[:, 0]))
    bad = forge(path, tmp_path / "forged_viable.cert", viable_next_to_wall, rehash=True)
    with pytest.raises(CertificateError) as e:
        verify(bad, spec)
    assert e.value.code == 5


def test_pickled_content_never_loads(paper_cert, tmp_path):
    spec, _, path = paper_cert
    with np.load(path, allow_pickle=False) as data:
        d = {k: data[k] for k in data.files}
    d["manifest"] = np.array([{"format": "followset.certificate/1"}], dtype=object)
    bad = tmp_path / "pickled.cert"
    with open(bad, "wb") as fh:
        np.savez(fh, **d)
    with pytest.raises(CertificateError) as e:
        Certificate.load(bad)
    assert e.value.code == 4


def test_cli_certify_and_verify_exit_codes(paper_cert, tmp_path, capsys):
    spec, _, path = paper_cert
    assert main(["verify", str(path), "--map", "paper"]) == 0
    assert json.loads(capsys.readouterr().out)["valid"] is True
    assert main(["verify", str(path), "--map", "harbor"]) == 3
    assert "does not match the map" in capsys.readouterr().err
    # too coarse a resolution: V cannot hold the cycle (or is empty), and certify says why
    code = main(["certify", "paper", "-o", str(tmp_path / "coarse.cert"), "--eps", "0.2", "--cell-size", "1.0"])
    assert code == 5
    err = capsys.readouterr().err
    assert "limit cycle is not inside the viable set" in err or "the viable set V is empty" in err, err


def test_cache_builds_once_and_never_uses_a_stale_file(tmp_path, monkeypatch):
    import followset.certificate as fc
    calls = []
    real = fc.certify

    def counting(*a, **k):
        calls.append(a[0].name)
        return real(*a, **k)
    monkeypatch.setattr(fc, "certify", counting)
    spec = load_map("paper")
    c1 = fc.cached_certificate(spec, tmp_path, progress=False)
    c2 = fc.cached_certificate(spec, tmp_path, progress=False)
    assert calls == ["paper"] and np.array_equal(c1.viable_cells, c2.viable_cells)
    (path,) = list(tmp_path.glob("*.cert"))
    assert spec.certificate_hash()[:16] in path.name
    # an altered cache file is rejected and rebuilt, not used
    forge(path, path, lambda d, man: d["inside"].__setitem__((0, 0, 1), d["inside"][0, 0, 1] + 1),
             rehash=False)
    c3 = fc.cached_certificate(spec, tmp_path, progress=False)
    assert calls == ["paper", "paper"]
    assert Certificate.load(path, spec).manifest["arrays_sha256"] == c3.manifest["arrays_sha256"]
    # another map (different content) gets another key
    d = spec.to_dict()
    d["obstacles"] = d["obstacles"][:0]
    from followset.mapspec import MapSpec
    other = MapSpec.from_dict(d)
    assert other.certificate_hash() != spec.certificate_hash()
