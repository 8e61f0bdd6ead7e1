"""The batched QR-Lohner enclosures of followset.viability hold every true trajectory."""

import numpy as np

from followset import VanDerPol
from followset.model import rk4_step
from followset.viability import flow_enclosures, split_cells


def test_batched_tubes_and_images_enclose_rk4():
    field = VanDerPol(mu=1.0, scale=0.1)
    rng = np.random.default_rng(3)
    lo = rng.uniform(-25, 20, size=(40, 2))
    cells = np.stack([lo, lo + 0.5], axis=2)                     # (N, 2, 2) boxes of 0.5 m
    horizon, dt, n_sub = 0.6, 0.05, 2
    fe = flow_enclosures(field, cells, horizon, dt, order=4, n_sub=n_sub)
    tube_lo, tube_hi, img_lo, img_hi, ok = fe.tube_lo, fe.tube_hi, fe.img_lo, fe.img_hi, fe.ok
    assert ok.mean() > 0.9
    h = horizon / int(np.ceil(horizon / dt - 1e-9))
    fine = 1e-3
    n_fine = int(round(horizon / fine))
    for i in np.nonzero(ok)[0]:
        starts = rng.uniform(cells[i, :, 0], cells[i, :, 1], size=(4, 2))
        (x0, x1), (y0, y1) = cells[i]
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        starts = np.concatenate([starts, corners])
        y = starts.copy()
        for k in range(1, n_fine + 1):
            y = rk4_step(field, y, fine)
            t = k * fine
            col = min(int(t / (h / n_sub) - 1e-9), tube_lo.shape[1] - 1)
            assert np.all((tube_lo[i, col] - 1e-7 <= y) & (y <= tube_hi[i, col] + 1e-7)), (i, t)
        assert np.all((img_lo[i] - 1e-7 <= y) & (y <= img_hi[i] + 1e-7)), i


def test_split_cells_tiles_the_boxes():
    boxes = np.array([[[0.0, 1.0], [0.0, 0.25]], [[1.0, 3.0], [0.0, 2.0]]])
    cells = split_cells(boxes, 0.5)
    w = cells[:, :, 1] - cells[:, :, 0]
    assert np.all(w <= 0.5) and np.isclose(np.prod(w, axis=1).sum(), 0.25 + 4.0)


# ------------------------------------------------------------------ the viable set itself
import pytest  # noqa: E402

from followset import follow_set, paper_problem, viable_set  # noqa: E402


@pytest.fixture(scope="module")
def paper_viable():
    paving = follow_set(eps=0.1, **paper_problem(hitch_bound=True))
    return paving, viable_set(paving, cell_size=0.5)


def _cycle(field, n=1400, dt=0.005):
    y = np.array([5.0, 0.0])
    for _ in range(int(100 / dt)):
        y = rk4_step(field, y, dt)
    pts = [y]
    for _ in range(n):
        y = rk4_step(field, y, dt)
        pts.append(y)
    return np.array(pts)


def test_viable_set_holds_the_limit_cycle_and_lies_inside(paper_viable):
    paving, V = paper_viable
    assert V.area > 0.3 * paving.inside_area
    assert V.contains(_cycle(paving.field)).all()
    # V ⊂ INSIDE: corners and centres of every kept cell are in INSIDE boxes
    c = V.cells
    pts = np.concatenate([c[:, :, 0], c[:, :, 1], np.stack([c[:, 0, 0], c[:, 1, 1]], 1),
                          np.stack([c[:, 0, 1], c[:, 1, 0]], 1), c.mean(axis=2)])
    assert paving.contains(pts).all()


def test_float_trajectories_from_v_never_leave_inside(paper_viable):
    """Independent of the interval code: RK4 from random points of V, two periods."""
    paving, V = paper_viable
    rng = np.random.default_rng(7)
    cells = V.cells[rng.choice(len(V.cells), 600)]
    y = rng.uniform(cells[:, :, 0], cells[:, :, 1])
    dt = 0.005
    steps_per_tau = int(round(V.horizon / dt))
    n = int(round(2 * paving.field.period / dt))
    for k in range(1, n + 1):
        y = rk4_step(paving.field, y, dt)
        if k % 10 == 0:
            assert paving.contains(y).all(), f"a trajectory left INSIDE at t={k * dt:.3f}"
        if k % steps_per_tau == 0:
            # at the abstraction's step times the trajectory is back in V (up to RK4's error)
            assert V.contains(y).mean() > 0.995


def test_image_rectangles_hold_rk4_images_and_lie_in_v(paper_viable):
    """The fixed point's condition, re-checked by sampling: for kept cells, the Lohner
    rectangle at the horizon holds the RK4 images of the cell's points, and the rectangle
    (densely sampled) lies in V."""
    paving, V = paper_viable
    rng = np.random.default_rng(11)
    cells = V.cells[rng.choice(len(V.cells), 40, replace=False)]
    fe = flow_enclosures(paving.field, cells, V.horizon, V.stats["dt"], order=V.stats["order"])
    assert fe.ok.all()
    c, Q, e = fe.rect_c[:, -1], fe.rect_Q[:, -1], fe.rect_e[:, -1]
    u = np.linspace(-1, 1, 7)
    grid = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    for i in range(len(cells)):
        y = rng.uniform(cells[i, :, 0], cells[i, :, 1], size=(25, 2))
        n_rk = int(np.ceil(V.horizon / 1e-3))
        for _ in range(n_rk):
            y = rk4_step(paving.field, y, V.horizon / n_rk)
        local = (y - c[i]) @ Q[i]              # coordinates in the rectangle's frame
        assert np.all(np.abs(local) <= e[i] + 1e-7)
        pts = c[i] + (grid * e[i]) @ Q[i].T
        assert V.contains(pts).all()
