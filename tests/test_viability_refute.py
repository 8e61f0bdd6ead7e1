"""viable_set(..., must_cover=B): the early refutation (followset.viability._refute_cover).

Claim tested: when the result says "stopped", no viable set computed without the parameter covers B (the
refutation is exact, though found on a few cells); otherwise the result is the full viable set, the same
cells bit for bit. Both time modes, with and without a disturbance, on a small Loiter problem.
"""

import numpy as np
import pytest

from followset import HitchAngle, Loiter, TankTrailer, Workspace, follow_set
from followset.certificate import cycle_tube
from followset.raster import Raster
from followset.viability import viable_set

FIELD = Loiter(center=(0.0, 0.0), radius=6.0, speed=1.0, gain=1.0)
BOX = ((-10.0, 10.0), (-10.0, 10.0))


@pytest.fixture(scope="module")
def paving():
    return follow_set(FIELD, TankTrailer(), [Workspace(BOX), HitchAngle(70.0)], box=BOX, eps=0.1)


def _covers(V, boxes) -> bool:
    if len(V.cells) == 0:
        return False
    r = Raster.union(np.asarray(V.box, float), V.cells)
    return bool(r.covered(boxes[:, :, 0], boxes[:, :, 1]).all())


CASES = [dict(disturbance=0.0, speed=None, time="rescaled"), dict(disturbance=0.01, speed=1.0, time="rescaled"),
         dict(disturbance=0.02, speed=1.0, time="real", horizon=1.0, dt=0.05)]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c['time']}-eps{c['disturbance']}")
def test_must_cover_gives_the_full_set_or_an_exact_refutation(paving, case):
    plain = viable_set(paving, cell_size=0.5, **case)
    assert len(plain.cells) > 0
    tube = cycle_tube(FIELD)[1].boxes
    rng = np.random.default_rng(3)
    # the cycle's tube (held by V at these ε), boxes inside V's cells, and boxes V cannot hold (the INSIDE
    # paving's rim, where the flow leaves, and a corner of the workspace outside every INSIDE box)
    c = plain.cells[rng.choice(len(plain.cells), 2, replace=False)].mean(axis=2)
    inner = np.stack([c - 0.01, c + 0.01], axis=2)                  # small boxes inside kept cells
    rim = paving.inside[np.argsort(np.abs(np.linalg.norm(paving.inside.mean(axis=2), axis=1) - 6.0))[-2:]]
    corner = np.array([[[9.6, 9.9], [9.6, 9.9]]])
    outcomes = []
    for boxes in (tube, inner[:1], inner[1:], rim[:1], rim[1:], corner):
        V = viable_set(paving, cell_size=0.5, must_cover=boxes, **case)
        if "stopped" in V.stats:
            assert len(V.cells) == 0
            assert not _covers(plain, boxes), "refuted, but the full viable set covers the boxes"
            outcomes.append("refuted")
        else:
            np.testing.assert_array_equal(V.cells, plain.cells)
            outcomes.append("full")
    assert outcomes[0] == "full" and outcomes[1] == "full" and outcomes[2] == "full"   # V covers these
    assert outcomes[-1] == "refuted"                                # no INSIDE box there: refuted at once
    assert "refuted" in outcomes[3:5]                               # the rim: found on a few cells


def test_a_set_that_cannot_hold_the_cycle_is_refuted_on_a_fraction_of_the_cells(paving):
    """With a disturbance too large for the cycle's neighbourhood, the refutation explores only the cells
    nearest to the tube, and the full computation agrees: its V does not cover the tube."""
    tube = cycle_tube(FIELD)[1].boxes
    case = dict(disturbance=0.3, speed=1.0, time="rescaled")
    V = viable_set(paving, cell_size=0.5, must_cover=tube, **case)
    plain = viable_set(paving, cell_size=0.5, **case)
    assert not _covers(plain, tube)
    assert "stopped" in V.stats, V.stats
    assert V.stats["explored_cells"] < 0.6 * V.stats["candidate_cells"]
