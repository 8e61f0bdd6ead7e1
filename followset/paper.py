"""The paper reproduced end to end: Fig. 7, 10, 11 and 12 and a timing report.

:func:`make_paper` writes into one folder

* ``fig7_closed_loop.png``   closed loop β(z) of the tank (blue) and trailer (magenta)
  converging to the Van der Pol cycle, drawn with the robot's shapes;
* ``fig10_configurations.png``  three states γ(y): internal collision, safe, obstacle collision;
* ``fig11_external.png``     external follow set on the ``paper`` map, the limit cycle and
  validated trajectories (interval Taylor tubes) on top;
* ``fig12_internal_paper_scale.png`` / ``fig12_internal_scale1.png``  internal follow sets
  (hitch bound 70°) for the Van der Pol field at scale 0.1 (paper) and 1;
* ``results.json`` / ``results.md``  boxes, areas and timings next to the paper's.

This module computes the results (``compute_*``: pavings, validated tubes, the
closed loop, the Fig. 10 configurations) and writes the report;
:mod:`followset.paper_figures` draws them (matplotlib's Agg backend). The limit
cycle is the field's own (:meth:`followset.fields.VectorField.limit_cycle`), the
float geometry :mod:`followset.geometry`. Progress goes to :mod:`logging`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import platform
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .geometry import distance_to_polyline, robot_hits_polygons, signed_distance_to_polygon

__all__ = ["PaperSettings", "make_paper", "validate_in_chunks", "robot_hits_polygons", "dense_cycle",
           "distance_to_polyline", "constraint_polygons", "ValidatedRun", "PavingResult", "ClosedLoopResult",
           "Candidates", "ConfigurationPanel", "ConfigurationsResult", "compute_fig11", "compute_fig12",
           "compute_viable_set", "compute_fig7", "configuration_candidates", "hitch_limit",
           "pick_internal_collision", "pick_safe", "pick_obstacle_collision", "compute_fig10", "write_markdown",
           "FIG7_START", "FIG10_REFERENCE", "PAPER_SECONDS", "FIGURE_FILES"]

log = logging.getLogger(__name__)

#: computing times the paper reports [s] (Fig. 11: "less than 90 seconds on a basic
#: laptop (1.7 GHz)"; Fig. 12: "obtained in 2 minutes")
PAPER_SECONDS = {"fig11_external": 90.0, "fig12_internal_paper_scale": 120.0,
                 "fig12_internal_scale1": 120.0}
PAPER_CLAIMS = {"fig11_external": "< 90 s (1.7 GHz laptop)", "fig12_internal_paper_scale": "2 min",
                "fig12_internal_scale1": "2 min"}

FIGURE_FILES = ("fig7_closed_loop.png", "fig10_configurations.png", "fig11_external.png",
                "fig12_internal_paper_scale.png", "fig12_internal_scale1.png", "viable_set.png")

#: Fig. 7 start s = (x1, x2, x3, x4, x5, v1): inside the cycle, trailer misaligned
#: with the field (x4 = -0.3 rad while Ψ points along +y2), tank at 1 m/s
FIG7_START = (11.0, 5.0, 0.5, -0.3, 1.0, 0.0)

#: Fig. 10 reference point [m]: left of the obstacle, where Ψ points along -y2 towards it;
#: panels (b) and (c) take the candidate nearest to it
FIG10_REFERENCE = (4.5, 0.0)

VERDICT_NAMES = {2: "INSIDE", 1: "UNDECIDED", 0: "OUTSIDE"}


@dataclasses.dataclass(frozen=True)
class PaperSettings:
    """Precisions and horizons of :func:`make_paper` (defaults: the full report, ~20 s)."""

    eps_external: float = 0.05        # [m] SIVIA precision, Fig. 11 (paper map)
    eps_internal_paper: float = 0.02  # [m] Fig. 12, Van der Pol scale 0.1 on [-30, 30]²
    eps_internal_scale1: float = 0.005  # [m] Fig. 12, scale 1 on [-4, 4]²
    sim_t_end: float = 40.0           # [s] Fig. 7 closed-loop horizon
    sim_dt: float = 0.02              # [s] Fig. 7 RK4 step (continuous closed loop)
    snapshot_every: float = 2.0       # [s] robot drawn every ... in Fig. 7
    spiral_t_end: float = 20.0        # [s] validated spirals from (±1, 0), Fig. 11
    chunk: float = 5.0                # [s] chunk length if a long tube blows up
    config_grid: int = 241            # grid points per side searched for Fig. 10
    validate_scale1: bool = True      # validate the scale-1 limit cycle (compiles a 2nd Taylor model)
    eps_viable: float = 0.1           # [m] follow set (all paper-map constraints) under the viable set
    viable_cell: float = 0.5          # [m] cell size of the viable-set abstraction

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "validate_scale1":
                if not isinstance(v, bool):
                    raise ValueError(f"PaperSettings: parameter 'validate_scale1' must be a bool, got {v!r}")
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"PaperSettings: parameter {f.name!r} must be a finite number > 0, "
                                 f"got {v!r}")
        if self.config_grid < 11:
            raise ValueError(f"PaperSettings: parameter 'config_grid' must be >= 11, got {self.config_grid}")

    @classmethod
    def fast(cls, **overrides) -> "PaperSettings":
        """Coarse settings for tests and quick looks (a few seconds plus compilation)."""
        base = dict(eps_external=0.2, eps_internal_paper=0.05, eps_internal_scale1=0.04, sim_t_end=20.0,
                    sim_dt=0.05, snapshot_every=2.0, spiral_t_end=10.0, config_grid=121,
                    validate_scale1=False, eps_viable=0.2, viable_cell=1.0)
        base.update(overrides)
        return cls(**base)


# ------------------------------------------------------------------ result structures
@dataclasses.dataclass
class ValidatedRun:
    """One validated trajectory: its summary (a ``results.json`` entry) and its tubes (to draw)."""

    summary: dict
    tubes: list


@dataclasses.dataclass
class PavingResult:
    """A follow-set figure's results: the ``results.json`` entry, the paving, Ψ's limit cycle (K, 2),
    the validated runs by name and, for the viable-set figure, the viable set."""

    entry: dict
    paving: object
    cycle: np.ndarray
    runs: dict[str, ValidatedRun] = dataclasses.field(default_factory=dict)
    viable: object | None = None


@dataclasses.dataclass
class ClosedLoopResult:
    """Fig. 7: the continuous closed loop from :data:`FIG7_START` and its convergence measures."""

    entry: dict               # results.json entry
    field: object
    robot: object
    t: np.ndarray             # (T,) [s]
    x: np.ndarray             # (T, 5) robot states
    y: np.ndarray             # (T, 2) trailer centre, eq. (3)
    tracking_error: np.ndarray   # (T,) |ẏ − Ψ(y)| [m/s]
    t_distance: np.ndarray       # (D,) times of the distances [s] (every 0.05 s and the last)
    distance: np.ndarray         # (D,) distance of y to the limit cycle [m]
    hitch_deg: np.ndarray        # (T,) |x3 − x4| [deg]
    cycle: np.ndarray            # (K, 2) one period of the limit cycle


@dataclasses.dataclass
class Candidates:
    """Fig. 10 candidate points y and what each pick rule needs, row by row."""

    y: np.ndarray          # (N, 2) grid points and centres of the internal paving's OUTSIDE boxes, |Ψ(y)| > 1e-9
    speed: np.ndarray      # (N,) |Ψ(y)| [m/s]
    x: np.ndarray          # (N, 5) states γ(y)
    hitch_deg: np.ndarray  # (N,) |x3 − x4| [deg]
    external: np.ndarray   # (N,) verdict of the external paving (2 INSIDE, 1 UNDECIDED, 0 OUTSIDE)
    internal: np.ndarray   # (N,) verdict of the internal paving
    distance_to_obstacle: np.ndarray   # (N,) signed float distance of y to the obstacle [m] (< 0 inside)
    distance_to_reference: np.ndarray  # (N,) |y − FIG10_REFERENCE| [m]


@dataclasses.dataclass
class ConfigurationPanel:
    """One Fig. 10 panel: the chosen state x = γ(y) and its verdicts."""

    key: str
    y: np.ndarray
    x: np.ndarray
    hitch_deg: float
    speed: float
    external_verdict: str
    internal_verdict: str
    float_contact: dict[str, bool]
    distance_to_obstacle: float

    def entry(self) -> dict:
        """The ``results.json`` entry of the panel."""
        return {"y": self.y.tolist(), "x": self.x.tolist(), "hitch_deg": self.hitch_deg, "speed": self.speed,
                "external_verdict": self.external_verdict, "internal_verdict": self.internal_verdict,
                "float_contact": dict(self.float_contact), "distance_to_obstacle": self.distance_to_obstacle}


@dataclasses.dataclass
class ConfigurationsResult:
    """Fig. 10: panels (a), (b), (c) (None: no grid point found), the pavings they are judged on."""

    panels: dict[str, ConfigurationPanel | None]
    hitch_limit: float
    ext_paving: object
    int_paving: object

    def entry(self) -> dict:
        return {k: (None if p is None else p.entry()) for k, p in self.panels.items()}


# ------------------------------------------------------------------ helpers
def dense_cycle(field, cyc: np.ndarray, k: int = 8) -> np.ndarray:
    """Refine RK4 cycle points by cubic Hermite interpolation with the tangents Ψ (k points per step).

    The step is taken as period / (K − 1), exact for one period; Fig. 7 passes
    1.05 periods (tangents then 5 % short: a smaller refinement, kept so the
    report's numbers do not change).
    """
    dt = float(field.period) / (len(cyc) - 1) if len(cyc) > 1 else 0.0
    p0, p1 = cyc[:-1, None, :], cyc[1:, None, :]
    m = field(cyc) * dt
    m0, m1 = m[:-1, None, :], m[1:, None, :]
    s = (np.arange(k) / k)[None, :, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return np.concatenate([(h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1).reshape(-1, 2), cyc[-1:]])


def constraint_polygons(constraints) -> list[np.ndarray]:
    """The obstacle polygons (each (k, 2)) of a list of constraints (those with a ``polygons`` attribute)."""
    return [np.asarray(p, float) for c in constraints for p in getattr(c, "polygons", ())]


def validate_in_chunks(field, y0, t_end: float, robot, constraints, chunk: float = 5.0, **integrator_kwargs):
    """:func:`followset.validated.validate_trajectory` over [0, t_end].

    One tube if the integration gets through; if the interval tube blows up
    (the result's ``blowup`` is set), the horizon is redone in chunks of ``chunk`` seconds,
    each restarting from the previous chunk's final box (still a sound enclosure
    of the whole set of trajectories). ``integrator_kwargs`` go to
    :class:`~followset.validated.TaylorIntegrator` (order, dt, tube_width). Returns (summary dict, list of tubes,
    list of (t0, TrajectoryResult)).
    """
    from .validated import TrajectoryStatus, validate_trajectory
    t0 = time.perf_counter()
    pieces: list[tuple[float, object]] = []
    error = None
    whole = validate_trajectory(field, y0, t_end, robot, constraints, **integrator_kwargs)
    if whole.blowup is None or whole.status is TrajectoryStatus.VIOLATED:   # a violation is final
        pieces.append((0.0, whole))
    else:   # the tube blew up (validate_trajectory then says UNKNOWN): redo the horizon in chunks
        log.info("validation over %.3g s blew up (%s); redoing in %.3g s chunks", t_end, whole.blowup, chunk)
        start, box = 0.0, np.asarray(y0, float)
        while start < t_end - 1e-12:
            span = min(chunk, t_end - start)
            res = validate_trajectory(field, box, span, robot, constraints, **integrator_kwargs)
            if res.blowup is not None and res.status is not TrajectoryStatus.VIOLATED:
                error = f"tube blew up after t = {start + res.t_reached:.3g} s: {res.blowup}"
                break
            pieces.append((start, res))
            if res.status is TrajectoryStatus.VIOLATED:
                break
            box = res.tube.final_box
            start += span
    statuses = [r.status for _, r in pieces]
    if error is not None or not pieces:
        status = "FAILED"
    elif TrajectoryStatus.VIOLATED in statuses:
        status = TrajectoryStatus.VIOLATED.value
    elif TrajectoryStatus.UNKNOWN in statuses:
        status = TrajectoryStatus.UNKNOWN.value
    else:
        status = TrajectoryStatus.VALIDATED.value

    def first(attr):
        for s, r in pieces:
            v = getattr(r, attr)
            if v is not None:
                return s + v
        return None
    reached = pieces[-1][0] + float(pieces[-1][1].tube.step_times[-1]) if pieces else 0.0
    tubes = [r.tube for _, r in pieces]
    summary = {"y0": np.asarray(y0, float).tolist(), "t_end": float(t_end), "t_reached": reached,
               "status": status, "chunks": len(pieces), "tube_boxes": int(sum(len(t.boxes) for t in tubes)),
               "final_width": tubes[-1].final_width if tubes else None,
               "max_width": float(max(np.max(t.boxes[:, :, 1] - t.boxes[:, :, 0]) for t in tubes)) if tubes else None,
               "first_violation_time": first("first_violation_time"),
               "first_unknown_time": first("first_unknown_time"),
               "seconds": time.perf_counter() - t0}
    if error:
        summary["error"] = error
    return summary, tubes, pieces


def _paving_entry(paving, seconds: float, key: str) -> dict:
    s = paving.summary()
    return {"eps": s["eps"], "boxes": s["boxes"], "area": s["area"], "seconds": seconds,
            "boxes_evaluated": s.get("boxes_evaluated"), "levels": s.get("levels"),
            "paper_seconds": PAPER_SECONDS.get(key), "paper_claim": PAPER_CLAIMS.get(key)}


def _pave(problem: dict, eps: float, progress, label: str):
    """Compile (warm-up on one box), then pave; returns (paving, setup seconds, paving seconds)."""
    from .sivia import classify_boxes, follow_set
    t0 = time.perf_counter()
    box = np.asarray(problem["box"], float)
    classify_boxes(problem["field"], problem["robot"], problem["constraints"], box[None])
    setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    paving = follow_set(eps=eps, progress=progress, **problem)
    secs = time.perf_counter() - t1
    log.info("%s: %r in %.2f s (+ %.2f s compilation)", label, paving, secs, setup)
    return paving, setup, secs


def _taylor_compile_seconds(field) -> float:
    """Seconds to build the field's Taylor model (symbolic Lie derivatives + code), timed apart from the tubes."""
    from .validated import TaylorIntegrator
    t0 = time.perf_counter()
    TaylorIntegrator(field).lohner  # builds the Taylor coefficients, cached per field for later integrators
    return time.perf_counter() - t0


def _validate_runs(field, robot, cons, runs: dict, settings: PaperSettings, label: str,
                   **integrator_kwargs) -> dict[str, ValidatedRun]:
    """Validate each run {name: (y0, t_end)} (:func:`validate_in_chunks`), in order."""
    out = {}
    for name, (y0, t_end) in runs.items():
        summ, tubes, _ = validate_in_chunks(field, y0, t_end, robot, cons, chunk=settings.chunk,
                                           **integrator_kwargs)
        out[name] = ValidatedRun(summ, tubes)
        log.info("%s %s: %s over %.3g s (final width %.2e m) in %.2f s", label, name, summ["status"],
                 t_end, summ["final_width"] or float("nan"), summ["seconds"])
    return out


# ------------------------------------------------------------------ Fig. 11, Fig. 12, viable set
def compute_fig11(settings: PaperSettings, progress) -> PavingResult:
    """External follow set of the paper map; validated spirals from (±1, 0) and one period of the cycle."""
    from .maps import paper_problem
    prob = paper_problem()
    field, robot, cons = prob["field"], prob["robot"], prob["constraints"]
    paving, setup, secs = _pave(prob, settings.eps_external, progress, "Fig. 11 external follow set")
    entry = _paving_entry(paving, secs, "fig11_external")
    entry["compile_seconds"] = setup
    entry["taylor_compile_seconds"] = _taylor_compile_seconds(field)
    cyc = field.limit_cycle()
    runs = {"spiral_from_(1,0)": (np.array([1.0, 0.0]), settings.spiral_t_end),
            "spiral_from_(-1,0)": (np.array([-1.0, 0.0]), settings.spiral_t_end),
            "limit_cycle": (cyc[0], field.period)}
    done = _validate_runs(field, robot, cons, runs, settings, "Fig. 11", tube_width=0.01 / field.scale)
    entry["trajectories"] = {k: done[k].summary for k in ("limit_cycle", "spiral_from_(1,0)", "spiral_from_(-1,0)")}
    return PavingResult(entry, paving, cyc, done)


def compute_fig12(scale: float, half_width: float, eps: float, progress, key: str, settings: PaperSettings,
                  validate: bool = True) -> PavingResult:
    """Internal follow set (hitch ≤ 70°) of Van der Pol at ``scale`` on [−half_width, half_width]²;
    with ``validate``, one validated period of the limit cycle."""
    from .maps import internal_problem
    prob = internal_problem(scale=scale, half_width=half_width)
    field = prob["field"]
    paving, setup, secs = _pave(prob, eps, progress, f"Fig. 12 internal follow set, scale {scale:g}")
    entry = _paving_entry(paving, secs, key)
    entry.update(compile_seconds=setup, scale=scale, box=[[-half_width, half_width]] * 2)
    cyc = field.limit_cycle()
    done: dict[str, ValidatedRun] = {}
    if validate:
        entry["taylor_compile_seconds"] = _taylor_compile_seconds(field)
        done = _validate_runs(field, prob["robot"], prob["constraints"], {"limit_cycle": (cyc[0], field.period)},
                              settings, f"Fig. 12 scale {scale:g}", tube_width=0.01 / scale)
        entry["trajectories"] = {k: r.summary for k, r in done.items()}
    return PavingResult(entry, paving, cyc, done)


def compute_viable_set(settings: PaperSettings, progress) -> PavingResult:
    """Beyond the paper: the viable subset V of the paper map's follow set (all constraints)."""
    from .maps import paper_problem
    from .viability import viable_set
    prob = paper_problem(hitch_bound=True)
    paving, setup, secs = _pave(prob, settings.eps_viable, progress, "follow set under the viable set")
    t0 = time.perf_counter()
    V = viable_set(paving, cell_size=settings.viable_cell, progress=progress)
    v_secs = time.perf_counter() - t0
    cyc = prob["field"].limit_cycle()
    entry = _paving_entry(paving, secs, "viable_set")
    entry["compile_seconds"] = setup
    entry["viable"] = {"area": V.area, "cells": int(len(V.cells)), "seconds": v_secs,
                       "cycle_in_V": bool(V.contains(cyc).all()),
                       **{k: V.stats[k] for k in ("candidate_cells", "iterations", "horizon", "dt",
                                                  "cell_size", "enclosure_failures")}}
    return PavingResult(entry, paving, cyc, viable=V)


# ------------------------------------------------------------------ Fig. 7
def compute_fig7(settings: PaperSettings) -> ClosedLoopResult:
    """The continuous closed loop a = β(z) from :data:`FIG7_START` (Van der Pol μ = 1, scale 0.1)."""
    from .controller import TrackingController
    from .fields import VanDerPol
    from .model import flat_from_state, hitch_angle
    from .robot import TankTrailer

    field = VanDerPol(mu=1.0, scale=0.1)
    ctrl = TrackingController(field)
    robot = TankTrailer(hitch=ctrl.hitch)
    t0 = time.perf_counter()
    res = ctrl.simulate_continuous(np.array(FIG7_START), settings.sim_t_end, dt=settings.sim_dt)
    sim_secs = time.perf_counter() - t0
    x, y, t = res.x, res.y, res.t
    z = flat_from_state(x, res.s[:, 5], ctrl.hitch)                       # eq. (5)
    ydot = z[:, 2:3] * np.stack([np.cos(z[:, 4]), np.sin(z[:, 4])], axis=-1)
    err = np.linalg.norm(ydot - field(y), axis=-1)
    cyc = field.limit_cycle()
    # distance to the cycle every 0.05 s (and at the end): 1.05 periods so the polyline closes
    every = max(1, int(round(0.05 / settings.sim_dt)))
    t_d = np.append(t[::every], t[-1]) if (len(t) - 1) % every else t[::every]
    y_d = np.concatenate([y[::every], y[-1:]]) if (len(t) - 1) % every else y[::every]
    dist = distance_to_polyline(y_d, dense_cycle(field, field.limit_cycle(n_periods=1.05)))
    hitch_deg = np.degrees(np.abs(hitch_angle(x)))
    log.info("Fig. 7: closed loop over %.3g s in %.2f s; final |ẏ-Ψ(y)| = %.2e m/s, distance to cycle %.3f m",
             settings.sim_t_end, sim_secs, err[-1], dist[-1])
    entry = {"start_state": list(FIG7_START), "t_end": settings.sim_t_end, "dt": settings.sim_dt,
             "seconds": sim_secs, "initial_tracking_error": float(err[0]), "final_tracking_error": float(err[-1]),
             "final_distance_to_cycle": float(dist[-1]), "max_hitch_deg": float(hitch_deg.max())}
    return ClosedLoopResult(entry, field, robot, t, x, y, err, t_d, dist, hitch_deg, cyc)


# ------------------------------------------------------------------ Fig. 10
def configuration_candidates(field, robot, ext_paving, int_paving, grid: int, obstacle: np.ndarray) -> Candidates:
    """Step 1 of Fig. 10: a grid² over [−30, 30]² plus the internal OUTSIDE box centres, where |Ψ| > 1e-9,
    with γ(y), the hitch angle, both pavings' verdicts and the distances the picks rank by."""
    from .flatness import gamma
    from .model import hitch_angle
    g = np.linspace(-30, 30, int(grid))
    pts = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    cand = np.concatenate([pts, int_paving.outside.mean(axis=2)])
    speed = np.linalg.norm(field(cand), axis=-1)
    ok = speed > 1e-9                      # γ(y) needs a direction of Ψ
    cand, speed = cand[ok], speed[ok]
    x = gamma(field, cand, robot.hitch)
    return Candidates(y=cand, speed=speed, x=x, hitch_deg=np.degrees(np.abs(hitch_angle(x))),
                      external=ext_paving.classify(cand), internal=int_paving.classify(cand),
                      distance_to_obstacle=signed_distance_to_polygon(cand, obstacle),
                      distance_to_reference=np.linalg.norm(cand - np.array(FIG10_REFERENCE), axis=1))


def hitch_limit(int_paving, default: float = 70.0) -> float:
    """The hitch bound [deg] of the internal paving's constraints (the last one with ``max_deg``)."""
    limit = default
    for c in int_paving.constraints:
        limit = float(getattr(c, "max_deg", limit))
    return limit


def pick_internal_collision(c: Candidates, limit: float) -> int | None:
    """(a): internal paving OUTSIDE, external INSIDE, float hitch angle > limit, |Ψ| ≥ 0.2 m/s; the largest angle."""
    sel = np.nonzero((c.internal == 0) & (c.hitch_deg > limit) & (c.external == 2) & (c.speed >= 0.2))[0]
    return int(sel[np.argmax(c.hitch_deg[sel])]) if sel.size else None


def pick_safe(c: Candidates, limit: float) -> int | None:
    """(b): both pavings INSIDE, hitch angle < limit, 1.5-2.5 m from the obstacle; nearest to the reference."""
    sel = np.nonzero((c.external == 2) & (c.internal == 2) & (c.hitch_deg < limit)
                     & (c.distance_to_obstacle > 1.5) & (c.distance_to_obstacle < 2.5))[0]
    return int(sel[np.argmin(c.distance_to_reference[sel])]) if sel.size else None


def pick_obstacle_collision(c: Candidates, robot, polygons) -> int | None:
    """(c): external paving OUTSIDE and, in floats, the robot touches an obstacle but the trailer does not.

    y 0.45-1 m from the obstacle (the trailer centre is clear, a colliding tank
    overlaps visibly); nearest to the reference point first.
    """
    sel = np.nonzero((c.external == 0) & (c.distance_to_obstacle > 0.45) & (c.distance_to_obstacle < 1.0))[0]
    for i in sel[np.argsort(c.distance_to_reference[sel])]:
        hits = robot_hits_polygons(robot, c.x[i], polygons)
        if any(hits.values()) and not hits["trailer"]:
            return int(i)
    return None


def compute_fig10(settings: PaperSettings, ext_paving, int_paving) -> ConfigurationsResult:
    """Three states γ(y) on the paper map, chosen programmatically:

    (a) internal collision: the internal paving (hitch 70°, same field) says OUTSIDE and the
        float hitch angle exceeds 70°; among those, the largest hitch angle with |Ψ(y)| ≥ 0.2 m/s;
    (b) safe: both pavings INSIDE, 1.5-2.5 m from the obstacle, nearest to the reference point;
    (c) obstacle collision: the external paving says OUTSIDE and, in floats, the robot touches the
        obstacle while the trailer does not (y 0.45-1 m from it); nearest to the reference point.
    """
    robot = ext_paving.robot
    polys = constraint_polygons(ext_paving.constraints)
    c = configuration_candidates(ext_paving.field, robot, ext_paving, int_paving, settings.config_grid, polys[0])
    limit = hitch_limit(int_paving)
    picks = {"a": pick_internal_collision(c, limit), "b": pick_safe(c, limit),
             "c": pick_obstacle_collision(c, robot, polys)}
    panels: dict[str, ConfigurationPanel | None] = {}
    for key, i in picks.items():
        if i is None:
            panels[key] = None
            continue
        hits = robot_hits_polygons(robot, c.x[i], polys)
        panels[key] = ConfigurationPanel(
            key=key, y=c.y[i], x=c.x[i], hitch_deg=float(c.hitch_deg[i]), speed=float(c.speed[i]),
            external_verdict=VERDICT_NAMES[int(c.external[i])], internal_verdict=VERDICT_NAMES[int(c.internal[i])],
            float_contact={k: bool(hv) for k, hv in hits.items()},
            distance_to_obstacle=float(c.distance_to_obstacle[i]))
    return ConfigurationsResult(panels, limit, ext_paving, int_paving)


# ------------------------------------------------------------------ report
def _fmt_area(v: float) -> str:
    return f"{v:.4g}"


def write_markdown(results: dict, path: Path) -> None:
    """``results.md``: the tables of :func:`make_paper`'s results dict."""
    f = results["figures"]
    lines = ["# The paper reproduced: follow sets, validated trajectories, timings", "",
             f"Machine: {results['machine']['cpus']} CPU(s), {results['machine']['platform']}, "
             f"Python {results['machine']['python']}. Total wall time {results['total_seconds']:.1f} s.", "",
             "## Follow sets (SIVIA)", "",
             "| figure | eps [m] | INSIDE boxes / m² | UNDECIDED boxes / m² | OUTSIDE boxes / m² "
             "| box m² | paving [s] | compile [s] | paper |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key in ("fig11_external", "fig12_internal_paper_scale", "fig12_internal_scale1"):
        e = f[key]
        b, a = e["boxes"], e["area"]
        lines.append(f"| {key} | {e['eps']:g} | {b['inside']} / {_fmt_area(a['inside'])} "
                     f"| {b['undecided']} / {_fmt_area(a['undecided'])} | {b['outside']} / {_fmt_area(a['outside'])} "
                     f"| {_fmt_area(a['total'])} | {e['seconds']:.2f} | {e['compile_seconds']:.2f} "
                     f"| {e['paper_claim']} |")
    lines += ["", "Paving time excludes the one-off compilation of the interval code "
              "(column 'compile', shared by later pavings of the same field type).", "",
              "## Validated trajectories (interval Taylor + QR-Lohner tubes of ẏ = Ψ(y))", "",
              "| figure | constraints | trajectory | y0 | horizon [s] | status | first proven violation [s] "
              "| final tube width [m] | tube boxes | chunks | seconds |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    cons_name = {"fig11_external": "obstacle + workspace", "fig12_internal_paper_scale": "hitch ≤ 70°",
                 "fig12_internal_scale1": "hitch ≤ 70°"}
    compile_notes = []
    for key in ("fig11_external", "fig12_internal_paper_scale", "fig12_internal_scale1"):
        for name, s in f[key].get("trajectories", {}).items():
            fv = "-" if s["first_violation_time"] is None else f"{s['first_violation_time']:.2f}"
            y0 = "(" + ", ".join(f"{v:.3f}" for v in s["y0"]) + ")"
            fw = "-" if s["final_width"] is None else f"{s['final_width']:.2e}"
            lines.append(f"| {key} | {cons_name[key]} | {name} | {y0} | {s['t_end']:.2f} | {s['status']} | {fv} "
                         f"| {fw} | {s['tube_boxes']} | {s['chunks']} | {s['seconds']:.2f} |")
        tc = f[key].get("taylor_compile_seconds")
        if tc is not None:
            compile_notes.append(f"{key} {tc:.2f} s")
    if compile_notes:
        lines += ["", "Taylor-model compilation (symbolic Lie derivatives up to order 11, once per field; "
                  "not included in 'seconds'): " + ", ".join(compile_notes) + "."]
    e7 = f["fig7_closed_loop"]
    lines += ["", "## Fig. 7: closed loop", "",
              f"Start s0 = {tuple(e7['start_state'])}, RK4 dt = {e7['dt']:g} s over {e7['t_end']:g} s "
              f"({e7['seconds']:.2f} s): tracking error |ẏ − Ψ(y)| {e7['initial_tracking_error']:.3g} → "
              f"{e7['final_tracking_error']:.2e} m/s, final distance to the limit cycle "
              f"{e7['final_distance_to_cycle']:.3f} m, max hitch angle {e7['max_hitch_deg']:.1f}°.", "",
              "## Fig. 10: configurations γ(y)", "",
              "| panel | y [m] | hitch [deg] | external paving | internal paving | float contact |",
              "|---|---|---|---|---|---|"]
    for k, c in f["fig10_configurations"].items():
        if c is None:
            lines.append(f"| {k} | not found | | | | |")
            continue
        contact = ", ".join(n for n, v in c["float_contact"].items() if v) or "none"
        lines.append(f"| {k} | ({c['y'][0]:.2f}, {c['y'][1]:.2f}) | {c['hitch_deg']:.1f} | "
                     f"{c['external_verdict']} | {c['internal_verdict']} | {contact} |")
    v = f.get("viable_set")
    if v is not None:
        vv = v["viable"]
        lines += ["", "## Viable set (beyond the paper)", "",
                  f"Follow set of the paper map with all constraints (obstacle, workspace, hitch ≤ 70°) "
                  f"at eps {v['eps']:g} m: INSIDE {_fmt_area(v['area']['inside'])} m² ({v['seconds']:.2f} s). "
                  f"Viable set V: {vv['cells']} of {vv['candidate_cells']} cells of {vv['cell_size']:g} m, "
                  f"{_fmt_area(vv['area'])} m², horizon {vv['horizon']:.2f} s, {vv['iterations']} iterations, "
                  f"{vv['seconds']:.1f} s; limit cycle in V: {vv['cycle_in_V']}."]
    lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")


def make_paper(out, settings: PaperSettings | None = None, progress: bool | None = None,
               on_stage: Callable[[str], None] | None = None) -> dict:
    """Compute every result, draw every figure (:mod:`followset.paper_figures`) and write the report
    into folder ``out``; returns the results dict."""
    from . import paper_figures as draw
    settings = PaperSettings() if settings is None else settings
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"make_paper: parameter 'out' must be a folder, {str(out)!r} is a file")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    figures: dict = {}

    def stage(msg):
        log.info("[%5.1f s] %s", time.perf_counter() - t_start, msg)
        if on_stage is not None:
            on_stage(msg)

    stage("Fig. 11: external follow set and validated trajectories")
    ext = compute_fig11(settings, progress)
    draw.draw_fig11(out / "fig11_external.png", ext)
    figures["fig11_external"] = ext.entry
    stage("Fig. 12: internal follow sets")
    int_paper = compute_fig12(0.1, 30.0, settings.eps_internal_paper, progress, "fig12_internal_paper_scale",
                              settings)
    draw.draw_fig12(out / "fig12_internal_paper_scale.png", int_paper, inset=((-0.95, 0.95), (-0.6, 0.6)))
    figures["fig12_internal_paper_scale"] = int_paper.entry
    int_scale1 = compute_fig12(1.0, 4.0, settings.eps_internal_scale1, progress, "fig12_internal_scale1",
                               settings, validate=settings.validate_scale1)
    draw.draw_fig12(out / "fig12_internal_scale1.png", int_scale1)
    figures["fig12_internal_scale1"] = int_scale1.entry
    stage("Fig. 10: configurations")
    configs = compute_fig10(settings, ext.paving, int_paper.paving)
    draw.draw_fig10(out / "fig10_configurations.png", configs)
    figures["fig10_configurations"] = configs.entry()
    stage("viable set")
    viable = compute_viable_set(settings, progress)
    draw.draw_viable_set(out / "viable_set.png", viable)
    figures["viable_set"] = viable.entry
    stage("Fig. 7: closed-loop simulation")
    loop = compute_fig7(settings)
    draw.draw_fig7(out / "fig7_closed_loop.png", loop, settings)
    figures["fig7_closed_loop"] = loop.entry
    from . import __version__
    results = {"followset_version": __version__, "settings": dataclasses.asdict(settings),
               "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                           "python": platform.python_version(), "processor": platform.processor()},
               "figures": figures, "files": list(FIGURE_FILES) + ["results.json", "results.md"],
               "total_seconds": time.perf_counter() - t_start}
    (out / "results.json").write_text(json.dumps(results, indent=2), encoding="utf-8")
    write_markdown(results, out / "results.md")
    stage(f"done: {out}")
    return results
