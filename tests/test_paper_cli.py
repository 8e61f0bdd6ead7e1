"""`followset paper`: the paper's figures and report, end to end (coarse --fast settings)."""

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from followset import cli
from followset.paper import FIGURE_FILES, PaperSettings, robot_hits_polygons

PAVING_KEYS = ("fig11_external", "fig12_internal_paper_scale", "fig12_internal_scale1")


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    rc = cli.main(["paper", "--fast", "--no-progress", "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "results.json").read_text())


def test_files_written(paper_run):
    out, res = paper_run
    for name in FIGURE_FILES + ("results.json", "results.md"):
        f = out / name
        assert f.is_file() and f.stat().st_size > 0, name
    for name in FIGURE_FILES:  # real PNGs of a readable size
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        assert w >= 600 and h >= 500, (name, w, h)
    md = (out / "results.md").read_text()
    assert "fig11_external" in md and "VALIDATED" in md and "< 90 s" in md and "2 min" in md


def test_results_pavings(paper_run):
    _, res = paper_run
    fast = PaperSettings.fast()
    assert set(PAVING_KEYS) <= set(res["figures"])
    eps = {"fig11_external": fast.eps_external, "fig12_internal_paper_scale": fast.eps_internal_paper,
           "fig12_internal_scale1": fast.eps_internal_scale1}
    for key in PAVING_KEYS:
        e = res["figures"][key]
        assert e["eps"] == eps[key]
        assert set(e["boxes"]) == {"inside", "undecided", "outside"}
        assert all(isinstance(v, int) and v >= 0 for v in e["boxes"].values())
        a = e["area"]
        assert a["inside"] > 0 and a["undecided"] >= 0 and a["outside"] >= 0
        assert math.isclose(a["inside"] + a["undecided"] + a["outside"], a["total"], rel_tol=1e-9)
        assert 0 < e["seconds"] < 60
        assert e["paper_seconds"] in (90.0, 120.0)
    assert res["figures"]["fig11_external"]["area"]["total"] == pytest.approx(3600.0)
    assert res["figures"]["fig12_internal_scale1"]["area"]["total"] == pytest.approx(64.0)
    # the obstacle and the walls leave a real OUTSIDE area on the paper map
    assert res["figures"]["fig11_external"]["area"]["outside"] > 50.0


def test_results_trajectories(paper_run):
    _, res = paper_run
    trajs = res["figures"]["fig11_external"]["trajectories"]
    cyc = trajs["limit_cycle"]
    assert cyc["status"] == "VALIDATED"
    assert 6.0 < cyc["t_end"] < 7.5 and cyc["t_reached"] == pytest.approx(cyc["t_end"])
    assert 0 <= cyc["final_width"] < 0.05 and cyc["seconds"] > 0
    # the spiral from (1, 0) runs the tank into the obstacle; its mirror image does not
    assert trajs["spiral_from_(1,0)"]["status"] == "VIOLATED"
    assert 0 < trajs["spiral_from_(1,0)"]["first_violation_time"] < 10
    assert trajs["spiral_from_(-1,0)"]["status"] == "VALIDATED"
    assert res["figures"]["fig12_internal_paper_scale"]["trajectories"]["limit_cycle"]["status"] == "VALIDATED"


def test_results_configurations_and_closed_loop(paper_run):
    from followset.maps import PAPER_OBSTACLE
    from followset.robot import TankTrailer
    _, res = paper_run
    cfg = res["figures"]["fig10_configurations"]
    assert cfg["a"]["hitch_deg"] > 70 and cfg["a"]["internal_verdict"] == "OUTSIDE"
    assert cfg["b"]["hitch_deg"] < 70 and cfg["b"]["external_verdict"] == "INSIDE"
    assert cfg["b"]["internal_verdict"] == "INSIDE" and not any(cfg["b"]["float_contact"].values())
    assert cfg["c"]["external_verdict"] == "OUTSIDE"
    hits = robot_hits_polygons(TankTrailer(), np.array(cfg["c"]["x"]), [np.array(PAPER_OBSTACLE)])
    assert any(hits.values()) and not hits["trailer"]
    f7 = res["figures"]["fig7_closed_loop"]
    assert f7["final_tracking_error"] < 1e-2 * f7["initial_tracking_error"]
    assert f7["final_distance_to_cycle"] < 0.5


def test_bad_argument_exit_code_and_name(tmp_path):
    r = subprocess.run([sys.executable, "-m", "followset", "paper", "--eps-external", "-1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--eps-external" in r.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("argv, name", [
    (["paper", "--eps-internal-paper", "abc"], "--eps-internal-paper"),
    (["paper", "--eps-internal-scale1", "nan"], "--eps-internal-scale1"),
    (["paper", "--bogus"], "--bogus"),
])
def test_bad_arguments_in_process(argv, name, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert name in capsys.readouterr().err


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "not_a_dir"
    f.write_text("x")
    with pytest.raises(SystemExit) as exc:
        cli.main(["paper", "--out", str(f)])
    assert exc.value.code == 2
    assert "--out" in capsys.readouterr().err


def test_help_lists_options(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["paper", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--out", "--fast", "--eps-external", "--progress"):
        assert opt in out


def test_settings_validation():
    with pytest.raises(ValueError, match="eps_external"):
        PaperSettings(eps_external=0)
    with pytest.raises(ValueError, match="config_grid"):
        PaperSettings(config_grid=3)


def test_validate_in_chunks_falls_back_when_the_tube_blows_up(monkeypatch):
    from followset import validated
    from followset.maps import paper_problem
    from followset.paper import validate_in_chunks
    real = validated.validate_trajectory
    calls = []

    def fake(field, y0, t_end, *args, **kwargs):
        calls.append(t_end)
        if t_end > 3.0:      # a blow-up: validate_trajectory reports it as UNKNOWN with the reason
            part = real(field, y0, 1.0, *args, **kwargs)
            return dataclasses.replace(part, status=validated.TrajectoryStatus.UNKNOWN, first_unknown_time=1.0,
                                       blowup="simulated blow-up")
        return real(field, y0, t_end, *args, **kwargs)
    monkeypatch.setattr(validated, "validate_trajectory", fake)
    p = paper_problem()
    summ, tubes, _ = validate_in_chunks(p["field"], np.array([-1.0, 0.0]), 5.0, p["robot"],
                                        p["constraints"], chunk=2.5)
    assert calls == [5.0, 2.5, 2.5]
    assert summ["status"] == "VALIDATED" and summ["chunks"] == 2 and len(tubes) == 2
    assert summ["t_reached"] == pytest.approx(5.0)
    # the second chunk starts from the first chunk's final box
    assert np.all(tubes[1].step_boxes[0] == tubes[0].final_box)
