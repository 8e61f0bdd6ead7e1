"""Validated integration: the tube must enclose every true trajectory (checked with fine RK4)."""

import numpy as np
import pytest

from followset import Obstacles, TankTrailer, VanDerPol, paper_problem
from followset.model import rk4_step
from followset.validated import TaylorIntegrator, TrajectoryStatus, validate_trajectory

FIELD = VanDerPol(mu=1.0, scale=0.1)


def _cycle_point():
    y = np.array([5.0, 0.0])
    for _ in range(8000):
        y = rk4_step(FIELD, y, 0.01)
    return y


CYCLE_POINT = _cycle_point()


def _rk4_path(field, y0, t_end, dt):
    ys = [np.asarray(y0, float)]
    for _ in range(int(round(t_end / dt))):
        ys.append(rk4_step(field, ys[-1], dt))
    return np.array(ys)


@pytest.mark.parametrize("field, y0, half, t_end", [
    (FIELD, CYCLE_POINT, 1e-6, 6.7),
    (FIELD, np.array([1.0, 0.0]), 1e-4, 8.0),
    (VanDerPol(mu=1.0, scale=1.0), np.array([0.5, 0.5]), 1e-3, 5.0),
])
def test_tube_encloses_fine_rk4_solutions(field, y0, half, t_end):
    box = np.stack([y0 - half, y0 + half], axis=1)
    tube = TaylorIntegrator(field, order=8, dt=0.05, tube_width=0.2).integrate(box, t_end)
    assert tube.t[0] == 0.0 and abs(tube.t[-1] - t_end) < 1e-9
    assert np.all(np.diff(tube.t) > 0)
    dt = 1e-3
    rng = np.random.default_rng(0)
    starts = np.concatenate([box[:, [0, 1]].T, box.T[[0, 1], [0, 1]][None],  # corners lo/hi
                             rng.uniform(box[:, 0], box[:, 1], size=(6, 2))])
    for s in starts:
        path = _rk4_path(field, s, t_end, dt)
        times = np.arange(len(path)) * dt
        # every sample lies in a tube box whose time span holds its time
        k = np.clip(np.searchsorted(tube.t, times, side="right") - 1, 0, len(tube.boxes) - 1)
        b = tube.boxes[k]
        # RK4 at dt = 1e-3 is accurate to ~1e-9 here; allow that, nothing more
        slack = 1e-8
        ok = np.all((b[:, :, 0] - slack <= path) & (path <= b[:, :, 1] + slack), axis=1)
        assert ok.all(), f"sample at t={times[~ok][0]} outside its tube box"
        # the step boxes hold the state at the step times
        for tj, bj in zip(tube.step_times, tube.step_boxes):
            p = path[int(round(tj / dt))]
            assert np.all((bj[:, 0] - slack <= p) & (p <= bj[:, 1] + slack))


def test_limit_cycle_tube_stays_thin():
    box = np.stack([CYCLE_POINT - 1e-6, CYCLE_POINT + 1e-6], axis=1)
    tube = TaylorIntegrator(FIELD, order=8, dt=0.05).integrate(box, 6.7)
    assert tube.final_width < 1e-3  # codac's CtcLohner at dt = 0.001 reaches ~1.3e-3


def test_limit_cycle_validates_on_paper_map():
    prob = paper_problem()
    res = validate_trajectory(prob["field"], CYCLE_POINT, 6.7, prob["robot"], prob["constraints"])
    assert res.status is TrajectoryStatus.VALIDATED
    assert bool(res) and res.first_violation_time is None and res.first_unknown_time is None


def test_trajectory_through_an_obstacle_is_violated_at_the_right_time():
    # a square obstacle placed on the limit cycle, 2 s downstream of CYCLE_POINT
    path = _rk4_path(FIELD, CYCLE_POINT, 6.7, 1e-3)
    hit = path[2000]
    square = [(hit[0] - 1, hit[1] - 1), (hit[0] + 1, hit[1] - 1), (hit[0] + 1, hit[1] + 1),
              (hit[0] - 1, hit[1] + 1)]
    obstacles = Obstacles([square])
    res = validate_trajectory(FIELD, CYCLE_POINT, 6.7, TankTrailer(), [obstacles])
    assert res.status is TrajectoryStatus.VIOLATED
    # float reference: first time the trailer rectangle's centre region reaches the square
    # (robot reach ≤ bounding radius); the proven violation must come no earlier than the
    # first time any part of the robot can touch it, and no later than the centre entering it
    d = np.max(np.abs(path - hit), axis=1)  # Chebyshev distance to the square's centre
    reach = TankTrailer().bounding_radius
    t_can_touch = np.argmax(d <= 1 + reach) * 1e-3
    t_centre_in = np.argmax(d <= 1) * 1e-3
    assert t_can_touch - 0.05 <= res.first_violation_time <= t_centre_in + 1e-9


def test_bad_arguments_name_the_parameter():
    integ = TaylorIntegrator(FIELD)
    with pytest.raises(ValueError, match="y0"):
        integ.integrate(np.array([np.nan, 0.0]), 1.0)
    with pytest.raises(ValueError, match="y0"):
        integ.integrate(np.array([[1.0, 0.0], [0.0, 1.0]]), 1.0)  # inverted
    with pytest.raises(ValueError, match="t_end"):
        integ.integrate(CYCLE_POINT, -1.0)
    with pytest.raises(ValueError, match="order"):
        TaylorIntegrator(FIELD, order=0)
    with pytest.raises(ValueError, match="dt"):
        TaylorIntegrator(FIELD, dt=float("nan"))


def test_paving_validate_sampled_trajectories():
    from followset import follow_set
    paving = follow_set(eps=0.1, **paper_problem())
    cycle = _rk4_path(FIELD, CYCLE_POINT, 6.7, 0.01)
    times = np.arange(len(cycle)) * 0.01
    ok = paving.validate(cycle, times)
    assert ok.status == "VALIDATED" and bool(ok)
    # a straight line through the obstacle's centre: violated when it enters the orange band
    line = np.stack([np.linspace(-10, 30, 401), np.full(401, 0.0)], axis=1)
    res = paving.validate(line, np.linspace(0, 40, 401))
    assert res.status == "VIOLATED"
    k = int(np.argmax(res.verdicts == 0))
    assert 4.0 < line[k, 0] < 10.0 and res.first_violation_time == pytest.approx(line[k, 0] + 10)
    with pytest.raises(ValueError, match="points"):
        paving.validate(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match="times"):
        paving.validate(cycle[:3], [0.0, 2.0, 1.0])


def test_spirals_from_near_the_equilibrium():
    """From (−1, 0) the spiral to the cycle validates. From (1, 0) — the start the issue names —
    the tank grazes the obstacle's corner near (14, −4.3) at t ≈ 6.64 s: the tube proves the
    violation, and an independent float check (RK4 + γ + shapely) finds the same contact."""
    import shapely

    from followset.flatness import gamma
    prob = paper_problem()
    f, robot, cons = prob["field"], prob["robot"], prob["constraints"]
    ok = validate_trajectory(f, np.array([-1.0, 0.0]), 15.0, robot, cons)
    assert ok.status is TrajectoryStatus.VALIDATED
    bad = validate_trajectory(f, np.array([1.0, 0.0]), 15.0, robot, cons)
    assert bad.status is TrajectoryStatus.VIOLATED
    poly = shapely.Polygon([(7, -3), (13, -6), (14, 2), (10, 6), (6, 2)])
    path = _rk4_path(f, np.array([1.0, 0.0]), 7.0, 1e-3)
    x = gamma(f, path)
    parts = robot.parts(x)
    hit = shapely.intersects(shapely.polygons(parts["tank"]), poly)
    t_float = np.argmax(hit) * 1e-3
    assert hit.any() and abs(t_float - bad.first_violation_time) < 0.1


def test_rational_field_tube_by_taylor_ad_encloses_rk4():
    """Loiter (rational) gets its Taylor coefficients by interval AD (not minutes of sympy
    expansion); the one-period tube from a box must hold RK4 solutions from its corners."""
    from followset.fields import Loiter
    from followset.validated import auto_ad as _ad_functions
    f = Loiter(center=(1.0, 2.0), radius=8.0, speed=1.5)
    assert _ad_functions(f, 8) is not None
    y0 = np.array([[8.999, 9.001], [1.999, 2.001]])
    tube = TaylorIntegrator(f, order=8, dt=f.period / 130, tube_width=0.2).integrate(y0, f.period)
    for c in [(0, 0), (0, 1), (1, 0), (1, 1)]:
        y = np.array([y0[0, c[0]], y0[1, c[1]]])
        n = 4000
        h = f.period / n
        for k in range(1, n + 1):
            y = rk4_step(f, y, h)
            t = k * h
            i = min(max(int(np.searchsorted(tube.t, t, side="right")) - 1, 0), len(tube.boxes) - 1)
            hit = [j for j in (i - 1, i, i + 1) if 0 <= j < len(tube.boxes)
                   and np.all(tube.boxes[j][:, 0] - 1e-9 <= y) and np.all(y <= tube.boxes[j][:, 1] + 1e-9)]
            assert hit, (c, t, y)
