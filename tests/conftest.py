"""Shared fixtures: one long closed-loop run of the paper's Fig. 7 set-up.

The run (RK4 on the continuous closed loop, dt = 3 ms, 45 s, a few robots at
once) is the expensive part of the model and controller tests, so it is made
once per session and shared.
"""

import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the numba cache the xdist controller fills once before the workers start (``tests/numba_warmup.py``)
WARM_NUMBA_CACHE = ROOT / ".numba_cache" / "warm"

# pytest-xdist workers (``make test`` runs two): each gets its own numba cache directory, set before numba is
# imported. Two processes writing the same cache index at once can crash one of them (seen in CI: a worker died
# while compiling), and a per-worker directory removes the race. A new worker directory starts as a copy of
# the warmed cache, so the 4 minutes of compilation are paid once, not once per worker and per subprocess.
if os.environ.get("PYTEST_XDIST_WORKER") and "NUMBA_CACHE_DIR" not in os.environ:
    _mine = ROOT / ".numba_cache" / os.environ["PYTEST_XDIST_WORKER"]
    if WARM_NUMBA_CACHE.is_dir() and not _mine.exists():
        shutil.copytree(WARM_NUMBA_CACHE, _mine.with_name(_mine.name + ".partial"), dirs_exist_ok=True)
        os.replace(_mine.with_name(_mine.name + ".partial"), _mine)
    os.environ["NUMBA_CACHE_DIR"] = str(_mine)

import numpy as np
import pytest
from hypothesis import settings

# CI runs the same hypothesis examples every time (reproducible); local runs explore new ones.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

from followset import TrackingController, VanDerPol

#: test modules that take tens of seconds each (campaigns, training, certificate builds in
#: subprocesses, the paper end to end): ``pytest -m "not slow"`` (``make check``) leaves them out;
#: ``make test`` and CI run everything
SLOW_MODULES = {
    "test_shield_campaign.py",      # 3 maps x random + adversarial campaigns, ~1 min per map
    "test_training.py",             # PPO/SAC smoke runs, demo --quick
    "test_training_untrusted.py",   # trains small models to load
    "test_certificate_trust.py",    # builds certificates in separate processes, forgeries
    "test_paper_cli.py",            # the paper end to end (--fast)
    "test_soundness.py",            # dense float checks of INSIDE/OUTSIDE boxes through Φ
    "test_viability_refute.py",     # viable sets with and without must_cover, 3 time modes (~30 s)
    "test_cli_hostile.py",          # ~45 CLI runs in subprocesses (one-line errors, exit codes, atomic writes)
    "test_viability_enclosures.py", # viable sets of the paper map against RK4
    "test_family.py",               # certifies a three-member family in worker processes, shielded episodes
}
#: single slow tests in otherwise fast modules
SLOW_TESTS = {
    "test_cache_builds_once_and_never_uses_a_stale_file",
    "test_tube_encloses_fine_rk4_solutions",
    "test_image_rectangles_hold_rk4_images_and_lie_in_v",
    "test_steps_enclose_fine_rk4",                  # test_lohner: fine RK4 references
    "test_tiny_benchmark_end_to_end_jobs_1_and_2",  # test_benchmark: two tiny trainings, twice
    "test_crashed_cell_is_reported_and_the_others_finish",
}


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: tens of seconds; deselect with -m 'not slow' (make check)")
    # the xdist controller (``-n N``): warm the numba cache once, in one process, before any worker exists
    if (getattr(config.option, "numprocesses", None) and not os.environ.get("PYTEST_XDIST_WORKER")
            and "NUMBA_CACHE_DIR" not in os.environ):
        _warm_numba_cache()


def _warm_numba_cache():
    """Run ``tests/numba_warmup.py`` with ``NUMBA_CACHE_DIR`` = :data:`WARM_NUMBA_CACHE`; a failure here
    fails the session with the warm-up's output (the same kernels would fail in the tests)."""
    log = logging.getLogger("conftest")
    for stale in (ROOT / ".numba_cache").glob("gw*"):    # worker caches of an earlier run: re-seeded below
        shutil.rmtree(stale, ignore_errors=True)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(WARM_NUMBA_CACHE)}
    run = subprocess.run([sys.executable, str(ROOT / "tests" / "numba_warmup.py")], env=env, cwd=ROOT,
                         capture_output=True, text=True)
    if run.returncode != 0:
        raise pytest.UsageError(f"numba warm-up failed (exit {run.returncode}):\n{run.stdout}{run.stderr}")
    log.info("numba warm-up: %s", run.stderr.strip().splitlines()[-1] if run.stderr.strip() else "done")


#: the heaviest test files, heaviest first (seconds per file in the CI log's "seconds per test file"). They
#: are collected first so that pytest-xdist (``--dist loadfile --no-loadscope-reorder``) starts them first:
#: longest-first keeps the two workers busy to the end (by default xdist orders files by test count, which
#: put the 10-minute campaign file last and left one worker idle for 8 minutes).
HEAVY_FIRST = (
    "test_shield_campaign.py", "test_family.py", "test_lohner.py", "test_benchmark.py", "test_shield_proof.py",
    "test_shield.py", "test_tail_proof.py", "test_validated.py", "test_certificate_trust.py", "test_cli_hostile.py",
    "test_certificate.py", "test_training.py", "test_training_untrusted.py", "test_env_continuous.py",
    "test_paper_cli.py", "test_model.py", "test_viability_enclosures.py", "test_soundness.py", "test_viability_refute.py",
)
_RANK = {name: k for k, name in enumerate(HEAVY_FIRST)}
_FILE_SECONDS: dict[str, float] = {}


def pytest_runtest_logreport(report):
    """Sum setup + call + teardown per test file (on the xdist controller: every worker's reports)."""
    path = report.nodeid.split("::")[0]
    _FILE_SECONDS[path] = _FILE_SECONDS.get(path, 0.0) + report.duration


def pytest_terminal_summary(terminalreporter):
    if not _FILE_SECONDS:
        return
    terminalreporter.write_sep("=", "seconds per test file (the 20 heaviest; order of HEAVY_FIRST in conftest)")
    for path, sec in sorted(_FILE_SECONDS.items(), key=lambda kv: -kv[1])[:20]:
        terminalreporter.write_line(f"{sec:8.1f}s  {path}")


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda it: _RANK.get(it.path.name, len(HEAVY_FIRST)))     # stable: order within files kept
    for item in items:
        name = getattr(item, "originalname", None) or item.name
        uses_fig7 = "fig7_run" in getattr(item, "fixturenames", ())     # the 45 s closed-loop run
        if item.path.name in SLOW_MODULES or name in SLOW_TESTS or uses_fig7:
            item.add_marker(pytest.mark.slow)

#: Fig. 7 start states s = (x1, x2, x3, x4, x5, v1), all off the limit cycle, with
#: the trailer misaligned with the field and the tank at various speeds
FIG7_STARTS = np.array([
    [11.0, 5.0, 0.5, -0.3, 1.0, 0.0],     # inside the cycle
    [-25.0, 10.0, 2.0, 1.5, 3.0, -0.5],   # outside the cycle
    [3.0, -2.0, -1.0, -0.8, 0.5, 0.2],    # near the (unstable) equilibrium
])
FIG7_DT = 0.003
FIG7_T_END = 45.0


@pytest.fixture(scope="session")
def fig7_run():
    ctrl = TrackingController(VanDerPol(mu=1.0, scale=0.1))
    res = ctrl.simulate_continuous(FIG7_STARTS, FIG7_T_END, dt=FIG7_DT)
    return ctrl, res
