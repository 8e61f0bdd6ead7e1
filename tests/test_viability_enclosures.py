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
