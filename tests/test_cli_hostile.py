"""The CLI and the engine under hostile flags (issue #10): atomic writes, bounded work, one-line errors."""

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import followset
from followset import cli
from followset.budget import EXIT_BUDGET, BudgetExceeded, work_budget
from followset.fields import SympyField
from followset.maps import paper_problem
from followset.mapspec import load_map
from followset.sivia import follow_set
from followset.validated import TaylorIntegrator, TrajectoryStatus, TubeBlowUp, validate_trajectory
from followset.viability import viable_set

FAST = ["--eps", "0.5", "--no-hitch"]     # a paving of the paper map in well under a second


def run_cli(*argv, timeout=120):
    return subprocess.run([sys.executable, "-m", "followset", *argv], capture_output=True, text=True,
                          timeout=timeout)


def one_line_error(stderr: str, command: str) -> str:
    """The whole of stderr is one line ``followset <command>: error: ...``; returns it."""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"followset {command}: error: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


def temp_files(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


@pytest.fixture
def old_outputs(tmp_path):
    """An earlier pave output p.npz / p.png that a failing write must leave byte-identical."""
    out = tmp_path / "p"
    assert cli.main(["pave", *FAST, "--out", str(out)]) == 0
    return out, {s: out.with_suffix(s).read_bytes() for s in (".npz", ".png")}


# ------------------------------------------------------------------ atomic writes
def test_pave_under_a_file_size_limit_keeps_the_old_files(old_outputs):
    out, before = old_outputs
    # a real failing write: RLIMIT_FSIZE far below the paving's size (SIGXFSZ ignored -> EFBIG)
    script = textwrap.dedent(f"""
        import resource, signal, sys
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (512, 512))
        from followset.cli import main
        sys.exit(main(["pave", "--eps", "0.4", "--no-hitch", "--out", {str(out)!r}]))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    line = one_line_error(r.stderr, "pave")
    assert "p.npz" in line and "unchanged" in line
    for suffix, data in before.items():
        assert out.with_suffix(suffix).read_bytes() == data, suffix
    assert temp_files(out.parent) == []


def test_figure_write_failing_mid_write_keeps_the_old_figure(old_outputs, monkeypatch, capsys):
    out, before = old_outputs
    real_fsync = os.fsync

    def fsync(fd):  # the disk fills up while the new figure's temporary file is flushed
        if ".p.png." in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)
    monkeypatch.setattr(os, "fsync", fsync)
    assert cli.main(["pave", "--eps", "0.4", "--no-hitch", "--out", str(out)]) == 1
    line = one_line_error(capsys.readouterr().err, "pave")
    assert "p.png" in line and "No space left" in line
    assert out.with_suffix(".png").read_bytes() == before[".png"]
    assert temp_files(out.parent) == []


def test_paving_save_failing_writer_keeps_the_old_file(tmp_path, monkeypatch):
    from followset import paving as paving_mod
    p = follow_set(eps=1.0, **paper_problem())
    path = p.save(tmp_path / "keep.npz")
    before = path.read_bytes()

    def half_then_fail(fh, **arrays):
        fh.write(b"PK\x03\x04 partial zip")
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(paving_mod.np, "savez_compressed", half_then_fail)
    with pytest.raises(OSError, match="keep.npz"):
        p.save(path)
    assert path.read_bytes() == before
    assert temp_files(tmp_path) == []


def test_demo_results_json_is_written_atomically(tmp_path, monkeypatch, capsys):
    # results.json goes through followset.atomic: a failure there is one line and leaves the old file
    (tmp_path / "results.json").write_text("old")
    calls = []
    from followset import atomic

    def boom(path, text, mode=None):
        calls.append(path)
        raise atomic.AtomicWriteError(errno.ENOSPC, f"cannot write {str(path)!r}: No space left on device")
    monkeypatch.setattr(cli, "atomic_write_text", boom)
    rc = cli.main(["demo", "--out", str(tmp_path), "--eps-external", "1.0", "--eps-internal", "0.5"])
    assert rc == 1
    assert "results.json" in one_line_error(capsys.readouterr().err, "demo")
    assert calls and (tmp_path / "results.json").read_text() == "old"


# ------------------------------------------------------------------ output paths checked first
@pytest.mark.parametrize("where", ["folder", "under_a_file"])
def test_certify_output_refused_before_computing(tmp_path, monkeypatch, capsys, where):
    import followset.certificate as certificate

    def must_not_run(*a, **k):
        raise AssertionError("certify ran although the output path cannot be written")
    monkeypatch.setattr(certificate, "certify", must_not_run)
    if where == "folder":
        target = tmp_path
    else:
        (tmp_path / "afile").write_text("x")
        target = tmp_path / "afile" / "x.cert"
    assert cli.main(["certify", "paper", "-o", str(target)]) == 1
    line = one_line_error(capsys.readouterr().err, "certify")
    assert str(target) in line


def test_pave_output_refused_before_computing(tmp_path, monkeypatch, capsys):
    import followset.sivia as sivia

    def must_not_run(*a, **k):
        raise AssertionError("follow_set ran although the output path cannot be written")
    monkeypatch.setattr(sivia, "follow_set", must_not_run)
    (tmp_path / "afile").write_text("x")
    assert cli.main(["pave", *FAST, "--out", str(tmp_path / "afile" / "p")]) == 1
    assert "afile" in one_line_error(capsys.readouterr().err, "pave")
    (tmp_path / "q.png").mkdir()  # the figure's path is a folder
    assert cli.main(["pave", *FAST, "--out", str(tmp_path / "q")]) == 1
    assert "q.png" in one_line_error(capsys.readouterr().err, "pave")


# ------------------------------------------------------------------ one-line errors, exit codes
@pytest.mark.parametrize("argv, code, names", [
    (["pave", "--eps", "1e-320"], 1, "'eps'"),            # was ZeroDivisionError
    (["pave", "--eps", "1e308"], 2, "--eps"),             # was OverflowError
    (["pave", "--eps", "1e-6"], EXIT_BUDGET, "eps=1e-06"),  # refused up front, not hours of work
    (["validate", "paper", "--y0", "1e300", "0", "--t-end", "1"], 2, "--y0"),   # was ArithmeticError
    (["validate", "paper", "--y0", "1", "0", "--t-end", "1e300"], 2, "--t-end"),  # ran forever
    (["validate", "paper", "--y0", "inf", "0", "--t-end", "1"], 2, "--y0"),
    (["validate", "paper", "--y0", "1", "0", "--half-width", "1e12", "--t-end", "1"], 1, "--half-width"),
    (["pave", "--max-boxes", "0"], 2, "--max-boxes"),
    (["certify", "paper", "-o", "x.cert", "--time-limit", "-1"], 2, "--time-limit"),
])
def test_hostile_flags_one_line_and_exit_code(tmp_path, argv, code, names):
    if argv[0] == "pave":
        argv = [*argv, "--out", str(tmp_path / "p")]
    r = run_cli(*argv)
    assert r.returncode == code, r.stderr
    assert names in one_line_error(r.stderr, argv[0])
    assert not (tmp_path / "p.npz").exists()


def _huge_map(tmp_path, bound):
    m = json.loads((Path(followset.__file__).parent / "data" / "maps" / "harbor.json").read_text())
    m.update(name="huge", workspace=[[-bound, bound], [-bound, bound]], obstacles=[])
    path = tmp_path / "huge.json"
    path.write_text(json.dumps(m))
    return path


@pytest.mark.parametrize("bound", [1e300, 1e20])
def test_huge_workspace_map_is_one_line(tmp_path, bound):
    r = run_cli("pave", str(_huge_map(tmp_path, bound)), "--out", str(tmp_path / "p"))
    assert r.returncode in (1, EXIT_BUDGET), r.stderr   # refused by the map loader or the box budget
    line = one_line_error(r.stderr, "pave")
    assert "workspace" in line or "max_boxes" in line


def test_max_boxes_reached(tmp_path):
    r = run_cli("pave", "--eps", "10", "--max-boxes", "10", "--out", str(tmp_path / "p"))
    assert r.returncode == EXIT_BUDGET
    line = one_line_error(r.stderr, "pave")
    assert "max_boxes=10" in line and "--max-boxes" in line and "SIVIA level" in line
    assert not (tmp_path / "p.npz").exists()


def test_time_limit_reached(tmp_path):
    # the paving takes over a second: a 0.01 s budget is always reached
    r = run_cli("pave", "--eps", "0.05", "--time-limit", "0.01", "--out", str(tmp_path / "p"))
    assert r.returncode == EXIT_BUDGET
    line = one_line_error(r.stderr, "pave")
    assert "time limit of 0.01 s" in line and "--time-limit" in line


def test_certify_budget_reaches_the_engine(tmp_path, capsys):
    # certify passes no budget argument: the context carries it into follow_set
    assert cli.main(["certify", "paper", "-o", str(tmp_path / "c.cert"), "--max-boxes", "50"]) == EXIT_BUDGET
    assert "max_boxes=50" in one_line_error(capsys.readouterr().err, "certify")
    assert not (tmp_path / "c.cert").exists()


def test_unexpected_error_is_one_line_with_a_hint(monkeypatch, capsys, tmp_path):
    import followset.sivia as sivia

    def bug(*a, **k):
        raise ZeroDivisionError("float division by zero")
    monkeypatch.setattr(sivia, "follow_set", bug)
    assert cli.main(["pave", *FAST, "--out", str(tmp_path / "p")]) == 1
    line = one_line_error(capsys.readouterr().err, "pave")
    assert "ZeroDivisionError" in line and "run with -v" in line


def test_keyboard_interrupt_exit_130(monkeypatch, capsys, tmp_path):
    import followset.sivia as sivia

    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(sivia, "follow_set", interrupted)
    assert cli.main(["pave", *FAST, "--out", str(tmp_path / "p")]) == 130
    one_line_error(capsys.readouterr().err, "pave")


def test_one_coordinate_bound():
    import followset.sivia
    import followset.validated
    assert cli.MAX_LENGTH == followset.sivia.MAX_COORD == followset.validated.MAX_COORD


def test_help_documents_the_budget_exit_code(capsys):
    with pytest.raises(SystemExit):
        cli.main(["pave", "--help"])
    out = capsys.readouterr().out
    assert "--max-boxes" in out and "--time-limit" in out and f"{EXIT_BUDGET} work budget reached" in out
    assert f"{EXIT_BUDGET} a work" in cli.__doc__


# ------------------------------------------------------------------ tube blow-up: UNKNOWN, exit 4
BLOWUP = SympyField("y1**2", "1")   # y1' = y1², y1(0) = 1: y1 = 1 / (1 - t) blows up at t = 1


def test_tube_blowup_is_unknown_not_an_exception():
    res = validate_trajectory(BLOWUP, np.array([1.0, 0.0]), 3.0)
    assert res.status is TrajectoryStatus.UNKNOWN
    assert res.blowup and "blew up" in res.blowup
    assert 0.9 < res.t_reached <= 1.0 and res.first_unknown_time <= res.t_reached
    # the partial tube is still sound: it holds the exact solution up to the blow-up
    for (t0, t1), box in zip(zip(res.tube.t[:-1], res.tube.t[1:]), res.tube.boxes):
        y1 = 1.0 / (1.0 - np.linspace(t0, t1, 5))
        assert np.all((box[0, 0] <= y1 * (1 + 1e-12)) & (y1 * (1 - 1e-12) <= box[0, 1]))


def test_integrator_blowup_carries_the_tube():
    with pytest.raises(TubeBlowUp) as exc:
        TaylorIntegrator(BLOWUP).integrate(np.array([1.0, 0.0]), 3.0)
    assert isinstance(exc.value, ArithmeticError)       # callers catching ArithmeticError still work
    assert exc.value.tube.t_reached == exc.value.t and len(exc.value.tube.boxes) > 0


def test_cli_tube_blowup_exit_4():
    field = json.dumps({"type": "SympyField", "psi1": "y1**2", "psi2": "1"})
    r = run_cli("validate", "paper", "--field", field, "--y0", "1", "0", "--t-end", "3",
                "--no-workspace", "--no-obstacles", "--no-hitch")
    assert r.returncode == 4, r.stderr
    rep = json.loads(r.stdout)
    assert rep["status"] == "UNKNOWN" and "blew up" in rep["blowup"] and rep["t_reached"] < 3
    assert "Traceback" not in r.stderr


def test_start_outside_the_workspace_is_violated_at_t0():
    # far outside the paper map (±30 m): the field overflows at once, yet the start itself is proven out
    spec = load_map("paper")
    kw = spec.problem()
    res = validate_trajectory(kw["field"], np.array([1e11, 0.0]), 1.0, kw["robot"], kw["constraints"])
    assert res.status is TrajectoryStatus.VIOLATED and res.first_violation_time == 0.0
    r = run_cli("validate", "paper", "--y0", "100", "0", "--t-end", "1")
    assert r.returncode == 3 and json.loads(r.stdout)["first_violation_time"] == 0.0


# ------------------------------------------------------------------ the engine, directly
@pytest.mark.parametrize("eps, exc, match", [
    (1e-320, ValueError, "'eps'"),
    (5e-324, ValueError, "'eps'"),
    (1e-6, BudgetExceeded, "eps=1e-06"),
])
def test_follow_set_refuses_extreme_eps_up_front(eps, exc, match):
    with pytest.raises(exc, match=match):
        follow_set(eps=eps, **paper_problem())


def test_follow_set_huge_eps_does_not_overflow():
    p = follow_set(eps=1e308, **paper_problem())
    assert p.stats["boxes_evaluated"] == 1 and len(p.undecided) + len(p.inside) + len(p.outside) == 1


@pytest.mark.parametrize("bound", [1e300, 1e20, 1e13])
def test_follow_set_refuses_huge_boxes(bound):
    kw = paper_problem()
    kw["box"] = ((-bound, bound), (-1.0, 1.0))
    with pytest.raises(ValueError, match="'box'"):
        follow_set(eps=0.5, **kw)


def test_max_boxes_argument_raises_budget_exceeded_a_runtime_error():
    with pytest.raises(RuntimeError) as exc:
        follow_set(eps=10.0, max_boxes=10, **paper_problem())
    assert isinstance(exc.value, BudgetExceeded) and exc.value.budget == "max_boxes" and exc.value.limit == 10
    assert "SIVIA level" in str(exc.value) and exc.value.where == "follow_set"


def test_nested_budgets_take_the_tighter():
    with work_budget(max_boxes=10):
        with work_budget(max_boxes=1000) as b:
            assert b.max_boxes == 10
            with pytest.raises(BudgetExceeded, match="max_boxes=10"):
                follow_set(eps=10.0, **paper_problem())
    assert follow_set(eps=10.0, **paper_problem()).stats["boxes_evaluated"] > 10   # no budget left over


@pytest.mark.parametrize("kw", [{"max_boxes": 0}, {"max_boxes": 2.5}, {"seconds": 0}, {"seconds": float("nan")}])
def test_work_budget_validates_its_parameters(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        with work_budget(**kw):
            pass


def test_validate_t_end_and_step_bounds():
    with pytest.raises(ValueError, match="t_end"):
        validate_trajectory(SympyField("y2", "-y1"), np.array([1.0, 0.0]), 1e300)
    with pytest.raises(ValueError, match="y0"):
        validate_trajectory(SympyField("y2", "-y1"), np.array([1e300, 0.0]), 1.0)


def test_integrator_honours_the_time_and_box_budget():
    field = SympyField("y2", "-y1")
    with work_budget(seconds=1e-9):
        with pytest.raises(BudgetExceeded) as exc:
            validate_trajectory(field, np.array([1.0, 0.0]), 1000.0)
    assert exc.value.budget == "time_limit" and exc.value.where == "validate"
    with work_budget(max_boxes=50):
        with pytest.raises(BudgetExceeded, match="tube boxes"):
            validate_trajectory(field, np.array([1.0, 0.0]), 1000.0)


@pytest.fixture(scope="module")
def coarse_paving():
    return follow_set(eps=0.5, **paper_problem(hitch_bound=True))


def test_viable_set_honours_the_budget(coarse_paving):
    with work_budget(max_boxes=20):
        with pytest.raises(BudgetExceeded) as exc:
            viable_set(coarse_paving, cell_size=0.5)
    assert exc.value.where == "viable_set" and exc.value.budget == "max_boxes"
    with work_budget(seconds=1e-9):
        with pytest.raises(BudgetExceeded) as exc:
            viable_set(coarse_paving, cell_size=0.5)
    assert exc.value.where == "viable_set" and exc.value.budget == "time_limit"
