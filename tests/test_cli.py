"""followset command line: pave a map file, validate trajectories, argument errors."""

import json
import os
import subprocess
from pathlib import Path
import sys

import numpy as np
import pytest

from followset.cli import main
from followset.mapspec import load_map


def test_pave_a_map_file_writes_paving_and_figure(tmp_path, capsys):
    spec = load_map("paper")
    path = tmp_path / "my_map.json"
    spec.to_json(path)
    out = tmp_path / "p"
    assert main(["pave", str(path), "--eps", "0.5", "--no-hitch", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (tmp_path / "p.npz").exists() and (tmp_path / "p.png").exists()
    area = summary["area"]
    assert area["inside"] + area["undecided"] + area["outside"] == pytest.approx(3600.0)
    assert area["outside"] > 50  # the obstacle's band and the walls


def test_validate_exit_codes(capsys):
    # on the paper map's field (slow Van der Pol): a point on the cycle validates...
    spec = load_map("paper")
    f = spec.field
    y = np.array([5.0, 0.0])
    from followset.model import rk4_step
    for _ in range(3000):
        y = rk4_step(f, y, 2.0)  # the paper map's field runs 20x slower than the paper's
    assert main(["validate", "paper", "--y0", str(y[0]), str(y[1]), "--t-end", "5"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "VALIDATED"
    # ...and a start inside the obstacle is proven to collide
    assert main(["validate", "paper", "--y0", "10.0", "0.0", "--t-end", "2"]) == 3
    rep = json.loads(capsys.readouterr().out)
    assert rep["status"] == "VIOLATED" and rep["first_violation_time"] is not None


@pytest.mark.parametrize("argv, name", [
    (["pave", "--eps", "-1"], "--eps"),
    (["validate", "paper", "--y0", "1", "--t-end", "1"], "--y0"),
    (["validate", "paper", "--y0", "1", "2", "--t-end", "nan"], "--t-end"),
    (["pave", "paper", "--field", "{not json"], "--field"),
    (["pave", "paper", "--field", '{"type": "Nope"}'], "--field"),
])
def test_bad_arguments_exit_2_naming_the_argument(argv, name):
    r = subprocess.run([sys.executable, "-m", "followset", *argv], capture_output=True, text=True)
    assert r.returncode == 2
    assert name in r.stderr
    assert len(r.stderr.splitlines()) == 1, r.stderr   # one line, no usage dump or traceback


def test_unknown_map_is_an_error_naming_it(tmp_path):
    # a relative path: the error quotes the map name shortened, and pytest-xdist's temp paths are long
    r = subprocess.run([sys.executable, "-m", "followset", "pave", "missing.json"], cwd=tmp_path,
                       env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1])),
                       capture_output=True, text=True)
    assert r.returncode == 1 and "missing.json" in r.stderr
