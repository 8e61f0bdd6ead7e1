"""Compile the numba kernels once, into ``$NUMBA_CACHE_DIR``, before the pytest-xdist workers start.

A cold numba cache costs about 4 minutes of compilation per process (the interval, Taylor and
Lohner kernels of a certify, then the env and shield kernels). Without this step each worker
paid it, and so did every subprocess a test starts before its worker had compiled (the
certificate-trust fixture builds two certificates in subprocesses: 7 min in CI). Here it is paid
once, in one process; ``conftest.py`` copies the result into each worker's own cache directory
(one writer per directory: two processes writing one index can crash one of them).

Run by ``conftest.pytest_configure`` on the xdist controller; ``python tests/numba_warmup.py``
does the same by hand. It exercises what the suite uses most: a certify (SIVIA, viable set,
tail proof, cycle check) on a small map, and shielded and unshielded env episodes on it.
"""

import logging
import time

import numpy as np

log = logging.getLogger("numba_warmup")

EPS, CELL = 0.2, 0.5
MAP = {"schema": "followset.map/1", "name": "warmup", "workspace": [[0.0, 24.0], [0.0, 24.0]],
       "obstacles": [{"name": "rock", "vertices": [[2.0, 2.0], [5.0, 2.0], [5.0, 5.0], [2.0, 5.0]]}],
       "hitch_bound_deg": 70.0, "robot": {"hitch": 1.0, "tank": [1.0, 0.6], "trailer": [0.6, 0.4]},
       "start": {"box": [[10.0, 14.0], [15.0, 18.0]], "heading_deg": [-30.0, 30.0], "speed": 1.0},
       "goals": [{"name": "g", "center": [12.0, 18.0], "radius": 2.0}],
       "field": {"type": "Loiter", "center": [12.0, 12.0], "radius": 5.0, "speed": 1.0, "gain": 1.0,
                 "clockwise": False}}


def warm() -> float:
    """Compile (or load) every kernel a certify and a shielded episode use; returns the seconds taken.
    Certificates and trust records go to a temporary folder: nothing is left in the user's cache."""
    import tempfile

    import gymnasium as gym

    import trailer_env  # noqa: F401  (registers TankTrailer-v0)
    from followset.certificate import certify
    from followset.mapspec import MapSpec

    t0 = time.perf_counter()
    spec = MapSpec.from_dict(MAP)
    cert = certify(spec, eps=EPS, cell_size=CELL, progress=False)
    log.info("certify compiled in %.0f s", time.perf_counter() - t0)
    for shield in (False, True):
        kw = {"shield": {"eps": EPS, "cell_size": CELL, "proved_only": False}, "certificate": cert,   # a tiny map: unproved tail
              "shield_cache": tempfile.mkdtemp(prefix="numba-warmup-")} if shield else {}
        for mode in ("flat", "velocity"):
            env = gym.make("TankTrailer-v0", map=spec, action_mode=mode, **kw)
            env.reset(seed=0)
            rng = np.random.default_rng(0)
            for _ in range(30):
                _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
                if term or trunc:
                    env.reset()
            env.close()
    return time.perf_counter() - t0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    log.info("numba kernels ready in %.0f s", warm())
