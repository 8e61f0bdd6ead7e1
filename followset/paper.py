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

Everything is drawn with matplotlib's Agg backend; progress goes to :mod:`logging`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import platform
import time
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["PaperSettings", "make_paper", "limit_cycle", "validate_in_chunks", "robot_hits_polygons",
           "FIG7_START", "PAPER_SECONDS", "FIGURE_FILES"]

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

TANK_COLOR = "#1f4fd8"
TRAILER_COLOR = "#d61fd6"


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


# ------------------------------------------------------------------ helpers
def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def limit_cycle(field, dt: float = 0.02, transient: float = 20.0, n_periods: float = 1.0) -> np.ndarray:
    """Points (K, 2) of Ψ's limit cycle (float RK4 after a transient), starting on the cycle.

    Cached per field (fields are frozen dataclasses); the start (2/scale, 0) is
    close to the Van der Pol cycle, so a short transient suffices.
    """
    return _limit_cycle(field, float(dt), float(transient), float(n_periods)).copy()


@functools.lru_cache(maxsize=16)
def _limit_cycle(field, dt, transient, n_periods):
    from .model import rk4_step
    y = np.array([2.0 / getattr(field, "scale", 1.0), 0.0]) + np.asarray(getattr(field, "center", (0, 0)))
    for _ in range(int(transient / dt)):
        y = rk4_step(field, y, dt)
    pts = [y]
    for _ in range(int(math.ceil(n_periods * getattr(field, "period", 7.0) / dt))):
        y = rk4_step(field, y, dt)
        pts.append(y)
    return np.array(pts)


def dense_cycle(field, cyc: np.ndarray, k: int = 8) -> np.ndarray:
    """Refine RK4 cycle points by cubic Hermite interpolation with the tangents Ψ (k points per step)."""
    dt = float(getattr(field, "period", 7.0)) / (len(cyc) - 1) if len(cyc) > 1 else 0.0
    p0, p1 = cyc[:-1, None, :], cyc[1:, None, :]
    m = field(cyc) * dt
    m0, m1 = m[:-1, None, :], m[1:, None, :]
    s = (np.arange(k) / k)[None, :, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    return np.concatenate([(h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1).reshape(-1, 2), cyc[-1:]])


def distance_to_polyline(points, poly) -> np.ndarray:
    """Float distance of each point (N, 2) to the polyline ``poly`` (K, 2)."""
    p = np.asarray(points, float)[:, None, :]
    a, b = poly[:-1][None], poly[1:][None]
    ab = b - a
    u = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-300), 0.0, 1.0)
    return np.min(np.linalg.norm(p - (a + u[..., None] * ab), axis=-1), axis=1)


def _streamline(field, y0, length: float, n: int = 120) -> np.ndarray:
    """Float streamline of Ψ through y0, ``length`` [m] of arc each way (RK4 on dy/ds = Ψ/|Ψ|)."""
    from .model import rk4_step

    def unit(sign):
        def f(y):
            v = field(y)
            return sign * v / max(float(np.linalg.norm(v)), 1e-12)
        return f
    halves = []
    for sign in (-1.0, 1.0):
        y, pts, f = np.asarray(y0, float), [], unit(sign)
        for _ in range(n):
            y = rk4_step(f, y, length / n)
            pts.append(y)
        halves.append(np.array(pts))
    return np.concatenate([halves[0][::-1], np.asarray(y0, float)[None], halves[1]])


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 != 0 and d2 != 0 and d3 != 0 and d4 != 0:
        return True

    def on(a, b, c):
        return (min(a[0], b[0]) <= c[0] <= max(a[0], b[0])) and (min(a[1], b[1]) <= c[1] <= max(a[1], b[1]))
    return ((d1 == 0 and on(q1, q2, p1)) or (d2 == 0 and on(q1, q2, p2))
            or (d3 == 0 and on(p1, p2, q1)) or (d4 == 0 and on(p1, p2, q2)))


def _inside_polygon(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MPath
    return MPath(poly).contains_points(pts)


def _shapes_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Float test: closed polygon/segment ``a`` (k, 2) meets polygon ``b`` (m, 2)."""
    ea = [(a[i], a[(i + 1) % len(a)]) for i in range(len(a) if len(a) > 2 else 1)]
    eb = [(b[i], b[(i + 1) % len(b)]) for i in range(len(b))]
    if any(_segments_cross(p, q, r, s) for p, q in ea for r, s in eb):
        return True
    if _inside_polygon(b, a[:1]).any():
        return True
    return len(a) > 2 and bool(_inside_polygon(a, b[:1]).any())


def robot_hits_polygons(robot, x, polygons) -> dict[str, bool]:
    """Float check of one state x (5,): which part (tank, trailer, hitch) touches a polygon."""
    parts = robot.parts(np.asarray(x, float))
    return {name: any(_shapes_intersect(np.asarray(shape), np.asarray(poly, float)) for poly in polygons)
            for name, shape in parts.items()}


def _polygons(constraints) -> list[np.ndarray]:
    return [np.asarray(p, float) for c in constraints for p in getattr(c, "polygons", ())]


def validate_in_chunks(field, y0, t_end: float, robot, constraints, chunk: float = 5.0, **integrator_kwargs):
    """:func:`followset.validated.validate_trajectory` over [0, t_end].

    One tube if the integration gets through; if the interval tube blows up
    (``ArithmeticError``), the horizon is redone in chunks of ``chunk`` seconds,
    each restarting from the previous chunk's final box (still a sound enclosure
    of the whole set of trajectories). ``integrator_kwargs`` go to
    :class:`~followset.validated.TaylorIntegrator` (order, dt, tube_width). Returns (summary dict, list of tubes,
    list of (t0, TrajectoryResult)).
    """
    from .validated import TrajectoryStatus, validate_trajectory
    t0 = time.perf_counter()
    pieces: list[tuple[float, object]] = []
    error = None
    try:
        pieces.append((0.0, validate_trajectory(field, y0, t_end, robot, constraints,
                                                      **integrator_kwargs)))
    except ArithmeticError as exc:
        log.info("validation over %.3g s blew up (%s); redoing in %.3g s chunks", t_end, exc, chunk)
        start, box = 0.0, np.asarray(y0, float)
        while start < t_end - 1e-12:
            span = min(chunk, t_end - start)
            try:
                res = validate_trajectory(field, box, span, robot, constraints, **integrator_kwargs)
            except ArithmeticError as exc2:
                error = f"tube blew up after t = {start:.3g} s: {exc2}"
                break
            pieces.append((start, res))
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


def _clip_paving(paving, xlim, ylim):
    """The paving restricted to boxes meeting the window (faster to draw a zoomed panel)."""
    def keep(b):
        if len(b) == 0:
            return b
        m = (b[:, 0, 1] >= xlim[0]) & (b[:, 0, 0] <= xlim[1]) & (b[:, 1, 1] >= ylim[0]) & (b[:, 1, 0] <= ylim[1])
        return b[m]
    return dataclasses.replace(paving, inside=keep(paving.inside), undecided=keep(paving.undecided),
                               outside=keep(paving.outside), stats=dict(paving.stats))


def _paving_legend_handles(paving, extra=()):
    from matplotlib.patches import Patch
    from .paving import COLORS
    h = [Patch(color=COLORS["inside"], label="INSIDE (proven safe)"),
         Patch(color=COLORS["undecided"], label="UNDECIDED"),
         Patch(color=COLORS["outside"], label="OUTSIDE (proven unsafe)")]
    if _polygons(paving.constraints):
        h.append(Patch(facecolor=COLORS["obstacle"], edgecolor="black", label="obstacle"))
    return h + list(extra)


# ------------------------------------------------------------------ Fig. 7
def _draw_robot(ax, robot, xi, alpha=0.85, lw=0.7, zorder=5):
    from matplotlib.patches import Polygon
    parts = robot.parts(xi)
    ax.add_patch(Polygon(parts["trailer"], closed=True, facecolor=TRAILER_COLOR, edgecolor="black",
                         lw=lw, alpha=alpha, zorder=zorder))
    ax.add_patch(Polygon(parts["tank"], closed=True, facecolor=TANK_COLOR, edgecolor="black",
                         lw=lw, alpha=alpha, zorder=zorder))
    h = parts["hitch"]
    ax.plot(h[:, 0], h[:, 1], color="black", lw=1.2, zorder=zorder + 1)


def fig7_closed_loop(path: Path, settings: PaperSettings) -> dict:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from .controller import TrackingController
    from .fields import VanDerPol
    from .model import flat_from_state, hitch_angle
    from .robot import TankTrailer

    plt = _pyplot()
    field = VanDerPol(mu=1.0, scale=0.1)
    ctrl = TrackingController(field)
    robot = TankTrailer(hitch=ctrl.hitch)
    t0 = time.perf_counter()
    res = ctrl.simulate_continuous(np.array(FIG7_START), settings.sim_t_end, dt=settings.sim_dt)
    sim_secs = time.perf_counter() - t0
    x, y, t = res.x, res.y, res.t
    tank = x[:, :2]
    z = flat_from_state(x, res.s[:, 5], ctrl.hitch)
    ydot = z[:, 2:3] * np.stack([np.cos(z[:, 4]), np.sin(z[:, 4])], axis=-1)
    err = np.linalg.norm(ydot - field(y), axis=-1)
    cyc = limit_cycle(field)
    every = max(1, int(round(0.05 / settings.sim_dt)))
    t_d = np.append(t[::every], t[-1]) if (len(t) - 1) % every else t[::every]
    y_d = np.concatenate([y[::every], y[-1:]]) if (len(t) - 1) % every else y[::every]
    dist = distance_to_polyline(y_d, dense_cycle(field, limit_cycle(field, n_periods=1.05)))
    hitch_deg = np.degrees(np.abs(hitch_angle(x)))
    log.info("Fig. 7: closed loop over %.3g s in %.2f s; final |ẏ-Ψ(y)| = %.2e m/s, distance to cycle %.3f m",
             settings.sim_t_end, sim_secs, err[-1], dist[-1])

    fig = plt.figure(figsize=(15.5, 7.4))
    gs = fig.add_gridspec(1, 3, width_ratios=[1.0, 0.5, 0.95])
    ax_full = fig.add_subplot(gs[0, 0])
    ax_zoom = fig.add_subplot(gs[0, 1])
    ax_err = fig.add_subplot(gs[0, 2])

    zoom_t, zoom_every = min(2.0, settings.sim_t_end), 0.4
    zoom = t <= zoom_t + 1e-9
    for ax, sel, every in ((ax_full, slice(None), settings.snapshot_every), (ax_zoom, zoom, zoom_every)):
        ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=1.0, ls="--", zorder=2)
        ax.plot(tank[sel, 0], tank[sel, 1], color=TANK_COLOR, lw=1.0, zorder=3)
        ax.plot(y[sel, 0], y[sel, 1], color=TRAILER_COLOR, lw=1.4, zorder=4)
        step = max(1, int(round(every / settings.sim_dt)))
        for i in range(0, len(t[sel]), step):
            _draw_robot(ax, robot, x[i])
        ax.plot(*y[0], marker="o", color="black", ms=5, zorder=7)
        ax.set_aspect("equal")
        ax.set_xlabel("$y_1$, $x_1$ [m]")
        ax.set_ylabel("$y_2$, $x_2$ [m]")
        ax.grid(alpha=0.3)
    zx = np.concatenate([tank[zoom], y[zoom]])
    lo, hi = zx.min(axis=0) - 1.0, zx.max(axis=0) + 1.0
    ax_zoom.set_xlim(lo[0], hi[0])
    ax_zoom.set_ylim(lo[1], hi[1])
    ax_full.set_title(f"Fig. 7: closed loop a = β(z), Van der Pol (μ = 1, scale 0.1), 0-{settings.sim_t_end:g} s, "
                      f"robot every {settings.snapshot_every:g} s\nfinal |ẏ − Ψ(y)| = {err[-1]:.1e} m/s, "
                      f"final distance to the cycle {dist[-1]:.2f} m", fontsize=10)
    ax_zoom.set_title(f"zoom on the start, 0-{zoom_t:g} s\n(robot every {zoom_every:g} s): the trailer\n"
                      f"turns from x4 = {FIG7_START[3]:g} rad onto Ψ", fontsize=10)
    ax_err.semilogy(t, np.maximum(err, 1e-12), color="#2ca02c", label="tracking error |ẏ − Ψ(y)| [m/s]")
    ax_err.semilogy(t_d, np.maximum(dist, 1e-12), color="black", label="distance of y to the limit cycle [m]")
    ax_err.semilogy(t, np.maximum(err[0] * (1 + t) * np.exp(-t), 1e-12), color="#2ca02c", ls=":",
                    label="(1 + t)·e^(−t)·|e(0)|: the double pole at −1")
    ax_err.set_xlabel("t [s]")
    ax_err.set_ylabel("[m/s], [m]")
    ax_err.grid(alpha=0.3, which="both")
    ax_err.set_ylim(1e-7, 10 ** math.ceil(math.log10(max(err.max(), dist.max(), 1e-6))))
    ax_err.set_title(f"convergence: error dynamics ë + 2ė + e = 0\n(floor ≈ RK4 error of dt = {settings.sim_dt:g} s); "
                     f"max hitch angle {hitch_deg.max():.0f}°", fontsize=10)
    ax_err.set_box_aspect(0.9)
    ax_err.legend(loc="upper right", fontsize=8)
    handles = [Patch(facecolor=TANK_COLOR, edgecolor="black", label="tank"),
               Patch(facecolor=TRAILER_COLOR, edgecolor="black", label="trailer"),
               Line2D([], [], color="black", lw=1.2, label="hitch"),
               Line2D([], [], color=TANK_COLOR, lw=1, label="tank centre (x1, x2)"),
               Line2D([], [], color=TRAILER_COLOR, lw=1.4, label="trailer centre y"),
               Line2D([], [], color="black", lw=1, ls="--", label="limit cycle of Ψ"),
               Line2D([], [], color="black", marker="o", ls="none", label="start y(0)")]
    ax_full.legend(handles=handles, loc="center", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"start_state": list(FIG7_START), "t_end": settings.sim_t_end, "dt": settings.sim_dt,
            "seconds": sim_secs, "initial_tracking_error": float(err[0]), "final_tracking_error": float(err[-1]),
            "final_distance_to_cycle": float(dist[-1]), "max_hitch_deg": float(hitch_deg.max())}


# ------------------------------------------------------------------ validated tubes on a paving
def _draw_tubes(ax, tubes, color, lw=2.5):
    for tube in tubes:
        tube.plot(ax=ax, color=color, label="_tube")
        ax.collections[-1].set_linewidth(lw)


def _tube_label(what: str, s: dict) -> str:
    msg = s["status"]
    if s["first_violation_time"] is not None:
        msg += f" at t = {s['first_violation_time']:.1f} s"
    elif s["status"] == "UNKNOWN" and s["first_unknown_time"] is not None:
        msg += f" from t = {s['first_unknown_time']:.1f} s"
    width = "" if s["final_width"] is None else f" (final width {s['final_width']:.1e} m)"
    return f"{what}, {s['t_end']:.1f} s: {msg}{width}"


def _validate_and_draw(ax, field, robot, cons, runs: dict, settings: PaperSettings, label: str,
                       **integrator_kwargs) -> tuple[dict, list]:
    """Validate each run {name: (y0, t_end, color, what)}, draw tubes; returns (summaries, legend handles)."""
    from matplotlib.lines import Line2D
    trajs, extra = {}, []
    for name, (y0, t_end, color, what) in runs.items():
        summ, tubes, _ = validate_in_chunks(field, y0, t_end, robot, cons, chunk=settings.chunk,
                                           **integrator_kwargs)
        trajs[name] = summ
        log.info("%s %s: %s over %.3g s (final width %.2e m) in %.2f s", label, name, summ["status"],
                 t_end, summ["final_width"] or float("nan"), summ["seconds"])
        _draw_tubes(ax, tubes, color, lw=3.0 if name == "limit_cycle" else 2.0)
        extra.append(Line2D([], [], color=color, lw=3, label=_tube_label(what, summ)))
        ax.plot(*summ["y0"], marker="o", color=color, mec="black", ms=6, zorder=8)
        if summ["first_violation_time"] is not None and tubes:
            # the tube box where the first proven violation starts
            tv, acc = summ["first_violation_time"], 0.0
            for tb in tubes:
                if tv <= acc + tb.t[-1]:
                    i = min(int(np.searchsorted(tb.t, tv - acc)), len(tb.boxes) - 1)
                    ax.plot(*tb.boxes[i].mean(axis=1), marker="X", color="black", ms=11, mec="white",
                            zorder=9)
                    break
                acc += tb.t[-1]
            extra.append(Line2D([], [], color="black", marker="X", ls="none", mec="white", ms=10,
                                label="first proven collision on the tube"))
    return trajs, extra


# ------------------------------------------------------------------ Fig. 11
def fig11_external(path: Path, settings: PaperSettings, progress) -> tuple[dict, object]:
    from matplotlib.lines import Line2D
    from .maps import paper_problem
    from .validated import TaylorIntegrator

    plt = _pyplot()
    prob = paper_problem()
    field, robot, cons = prob["field"], prob["robot"], prob["constraints"]
    paving, setup, secs = _pave(prob, settings.eps_external, progress, "Fig. 11 external follow set")
    entry = _paving_entry(paving, secs, "fig11_external")
    entry["compile_seconds"] = setup

    t0 = time.perf_counter()
    TaylorIntegrator(field)._fns  # symbolic Lie derivatives + code generation, timed apart
    entry["taylor_compile_seconds"] = time.perf_counter() - t0
    cyc = limit_cycle(field)

    fig, ax = plt.subplots(figsize=(8.6, 9.4))
    paving.plot(ax=ax, legend=False)
    runs = {"spiral_from_(1,0)": (np.array([1.0, 0.0]), settings.spiral_t_end, "#d62728", "tube from (1, 0)"),
            "spiral_from_(-1,0)": (np.array([-1.0, 0.0]), settings.spiral_t_end, "#00b7c7",
                                   "tube from (−1, 0)"),
            "limit_cycle": (cyc[0], field.period, "#0044ff", "limit-cycle tube")}
    trajs, extra = _validate_and_draw(ax, field, robot, cons, runs, settings, "Fig. 11",
                                      tube_width=0.01 / field.scale)
    entry["trajectories"] = {k: trajs[k] for k in ("limit_cycle", "spiral_from_(1,0)", "spiral_from_(-1,0)")}
    ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=0.8, ls="--", zorder=7)
    extra.append(Line2D([], [], color="black", lw=0.8, ls="--", label="limit cycle of Ψ (float RK4)"))
    st = trajs["limit_cycle"]["status"]
    ax.set_title(f"Fig. 11: external follow set, paper map, Van der Pol scale 0.1\n"
                 f"eps = {paving.eps:g} m: {secs:.1f} s here (paper: < 90 s); limit cycle {st}", fontsize=11)
    handles = _paving_legend_handles(paving)
    ax.legend(handles=handles + extra, loc="upper center", fontsize=8, framealpha=0.92,
              bbox_to_anchor=(0.5, -0.07), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return entry, paving


# ------------------------------------------------------------------ viable set
def fig_viable_set(path: Path, settings: PaperSettings, progress) -> dict:
    """Beyond the paper: the viable subset V of the paper map's follow set (all constraints)."""
    from matplotlib.patches import Patch
    from .maps import paper_problem
    from .viability import viable_set

    plt = _pyplot()
    prob = paper_problem(hitch_bound=True)
    paving, setup, secs = _pave(prob, settings.eps_viable, progress, "follow set under the viable set")
    t0 = time.perf_counter()
    V = viable_set(paving, cell_size=settings.viable_cell, progress=progress)
    v_secs = time.perf_counter() - t0
    cyc = limit_cycle(prob["field"])
    entry = _paving_entry(paving, secs, "viable_set")
    entry["compile_seconds"] = setup
    entry["viable"] = {"area": V.area, "cells": int(len(V.cells)), "seconds": v_secs,
                       "cycle_in_V": bool(V.contains(cyc).all()),
                       **{k: V.stats[k] for k in ("candidate_cells", "iterations", "horizon", "dt",
                                                  "cell_size", "enclosure_failures")}}
    fig, ax = plt.subplots(figsize=(8.2, 8.8))
    paving.plot(ax=ax, legend=False)
    V.plot(ax, alpha=0.55)
    ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=1.0, label="limit cycle of Ψ")
    ax.set_title(f"Viable set V ⊂ follow set (obstacle, workspace, hitch ≤ 70°), paper map\n"
                 f"V = {V.area:.0f} m² of {paving.inside_area:.0f} m² INSIDE, {v_secs:.1f} s; "
                 f"limit cycle in V: {entry['viable']['cycle_in_V']}", fontsize=10)
    handles = _paving_legend_handles(paving, extra=[
        Patch(color="#1f4fff", alpha=0.55, label="viable set V (flow provably stays in INSIDE)")])
    handles += [h for h in ax.get_lines() if not h.get_label().startswith("_")]
    ax.legend(handles=handles, loc="upper center", fontsize=8, framealpha=0.92,
              bbox_to_anchor=(0.5, -0.07), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return entry


# ------------------------------------------------------------------ Fig. 12
def fig12_internal(path: Path, scale: float, half_width: float, eps: float, progress, key: str,
                   settings: PaperSettings, validate: bool = True,
                   inset: tuple | None = None) -> tuple[dict, object]:
    from matplotlib.lines import Line2D
    from .maps import internal_problem

    plt = _pyplot()
    prob = internal_problem(scale=scale, half_width=half_width)
    field = prob["field"]
    paving, setup, secs = _pave(prob, eps, progress, f"Fig. 12 internal follow set, scale {scale:g}")
    entry = _paving_entry(paving, secs, key)
    entry.update(compile_seconds=setup, scale=scale, box=[[-half_width, half_width]] * 2)
    cyc = limit_cycle(field)
    fig, ax = plt.subplots(figsize=(8.0, 8.9))
    paving.plot(ax=ax, legend=False)
    extra = []
    status = ""
    if validate:
        from .validated import TaylorIntegrator
        t0 = time.perf_counter()
        TaylorIntegrator(field)._fns  # cached across figures for the same field
        entry["taylor_compile_seconds"] = time.perf_counter() - t0
        trajs, extra = _validate_and_draw(
            ax, field, prob["robot"], prob["constraints"],
            {"limit_cycle": (cyc[0], field.period, "#0044ff", "limit-cycle tube (hitch ≤ 70°)")},
            settings, f"Fig. 12 scale {scale:g}", tube_width=0.01 / scale)
        entry["trajectories"] = trajs
        status = f"; limit cycle {trajs['limit_cycle']['status']}"
    ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=0.9, ls="--", zorder=7)
    extra.append(Line2D([], [], color="black", lw=0.9, ls="--", label="limit cycle of Ψ (float RK4)"))
    if inset is not None:
        (x0, x1), (y0, y1) = inset
        w = 0.28  # lower-right corner: outside the Van der Pol cycle
        axi = ax.inset_axes([0.69, 0.03, w, w * (y1 - y0) / (x1 - x0)])
        _clip_paving(paving, (x0, x1), (y0, y1)).plot(ax=axi, legend=False)
        axi.set_xlim(x0, x1)
        axi.set_ylim(y0, y1)
        axi.set_xlabel("")
        axi.set_ylabel("")
        axi.tick_params(labelsize=7)
        axi.set_title("zoom near the equilibrium [m]", fontsize=8)
        ax.indicate_inset_zoom(axi, edgecolor="black")
    ax.set_title(f"Fig. 12: internal follow set, hitch |x3 − x4| ≤ 70°, Van der Pol scale {scale:g}\n"
                 f"eps = {eps:g} m: {secs:.2f} s here (paper: 2 min){status}\n"
                 f"OUTSIDE {paving.outside_area:.3g} m², UNDECIDED {paving.undecided_area:.3g} m², "
                 f"INSIDE {paving.inside_area:.4g} m²", fontsize=10)
    ax.legend(handles=_paving_legend_handles(paving) + extra, loc="upper center", fontsize=8,
              framealpha=0.92, bbox_to_anchor=(0.5, -0.07), ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return entry, paving


# ------------------------------------------------------------------ Fig. 10
def fig10_configurations(path: Path, settings: PaperSettings, ext_paving, int_paving) -> dict:
    """Three states γ(y) on the paper map, chosen programmatically:

    (a) internal collision: the internal paving (hitch 70°, same field) says OUTSIDE and the
        float hitch angle exceeds 70°; among those, the largest hitch angle with |Ψ(y)| ≥ 0.2 m/s;
    (b) safe: both pavings INSIDE, 1.5-2.5 m from the obstacle, nearest to the reference point;
    (c) obstacle collision: the external paving says OUTSIDE and, in floats, the robot touches the
        obstacle while the trailer does not (y 0.45-1 m from it); nearest to the reference point.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon
    from .flatness import gamma
    from .model import hitch_angle
    from .paving import COLORS

    plt = _pyplot()
    field, robot = ext_paving.field, ext_paving.robot
    polys = _polygons(ext_paving.constraints)
    obstacle = polys[0]
    ref = np.array([4.5, 0.0])  # left of the obstacle, where Ψ points along -y2 towards it
    n = int(settings.config_grid)
    g = np.linspace(-30, 30, n)
    grid = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    cand = np.concatenate([grid, int_paving.outside.mean(axis=2)])
    speed = np.linalg.norm(field(cand), axis=-1)
    ok = speed > 1e-9
    cand, speed = cand[ok], speed[ok]
    x = gamma(field, cand, robot.hitch)
    hitch = np.degrees(np.abs(hitch_angle(x)))
    ext = ext_paving.classify(cand)
    inn = int_paving.classify(cand)
    limit = 70.0
    for c in int_paving.constraints:
        limit = float(getattr(c, "max_deg", limit))
    from matplotlib.path import Path as MPath
    opath = MPath(obstacle)
    # distance of y to the obstacle boundary (float)
    edges = np.stack([obstacle, np.roll(obstacle, -1, axis=0)], axis=1)

    def dist_to_obstacle(p):
        a, b = edges[:, 0], edges[:, 1]
        ab = b - a
        u = np.clip(np.einsum("kj,nkj->nk", ab, p[:, None, :] - a) / np.sum(ab * ab, axis=1), 0, 1)
        proj = a + u[..., None] * ab
        d = np.min(np.linalg.norm(p[:, None, :] - proj, axis=-1), axis=1)
        return np.where(opath.contains_points(p), -d, d)
    dobs = dist_to_obstacle(cand)
    dref = np.linalg.norm(cand - ref, axis=1)
    picks = {}
    sel_a = np.nonzero((inn == 0) & (hitch > limit) & (ext == 2) & (speed >= 0.2))[0]
    if sel_a.size:
        picks["a"] = sel_a[np.argmax(hitch[sel_a])]
    sel_b = np.nonzero((ext == 2) & (inn == 2) & (hitch < limit) & (dobs > 1.5) & (dobs < 2.5))[0]
    if sel_b.size:
        picks["b"] = sel_b[np.argmin(dref[sel_b])]
    # trailer centre 0.45-1 m from the obstacle: the trailer is clear, a colliding tank overlaps visibly
    sel_c = np.nonzero((ext == 0) & (dobs > 0.45) & (dobs < 1.0))[0]
    sel_c = sel_c[np.argsort(dref[sel_c])]
    for i in sel_c:
        hits = robot_hits_polygons(robot, x[i], polys)
        if any(hits.values()) and not hits["trailer"]:
            picks["c"] = i
            break
    names = {"a": "internal collision", "b": "safe", "c": "collision with the obstacle"}
    verdict_name = {2: "INSIDE", 1: "UNDECIDED", 0: "OUTSIDE"}
    out = {}
    fig, axes = plt.subplots(1, 3, figsize=(16, 6.2))
    for ax, key in zip(axes, ("a", "b", "c")):
        if key not in picks:
            ax.set_title(f"({key}) {names[key]}: no grid point found")
            ax.set_axis_off()
            out[key] = None
            continue
        i = picks[key]
        yi, xi = cand[i], x[i]
        hits = robot_hits_polygons(robot, xi, polys)
        pav = int_paving if key == "a" else ext_paving
        half = 1.6 if key == "a" else 3.0
        win = ((yi[0] - half, yi[0] + half), (yi[1] - half, yi[1] + half))
        _clip_paving(pav, *win).plot(ax=ax, legend=False, obstacles=True)
        for coll in ax.collections:
            coll.set_alpha(0.35)
        stream = _streamline(field, yi, 1.1 * half)
        ax.plot(stream[:, 0], stream[:, 1], color="0.2", lw=1.1, ls="--", zorder=4)
        k = int(0.85 * len(stream))
        ax.annotate("", xy=stream[k + 1], xytext=stream[k - 3],
                    arrowprops=dict(arrowstyle="-|>", color="0.2", lw=1.1, mutation_scale=16), zorder=9)
        parts = robot.parts(xi)
        ax.add_patch(Polygon(parts["trailer"], closed=True, facecolor=TRAILER_COLOR, edgecolor="black",
                             lw=0.8, zorder=6))
        ax.add_patch(Polygon(parts["tank"], closed=True, facecolor=TANK_COLOR, edgecolor="black",
                             lw=0.8, zorder=6))
        ax.plot(parts["hitch"][:, 0], parts["hitch"][:, 1], color="black", lw=1.5, zorder=7)
        ax.plot(*yi, marker="o", color="white", mec="black", ms=5, zorder=8)
        ax.set_xlim(yi[0] - half, yi[0] + half)
        ax.set_ylim(yi[1] - half, yi[1] + half)
        ax.set_aspect("equal")
        verdict = verdict_name[int((inn if key == "a" else ext)[i])]
        which = "internal (hitch 70°)" if key == "a" else "external (paper map)"
        if key == "c":
            touched = ", ".join(k for k, hv in hits.items() if hv)
            detail = f"; {touched} touches the obstacle"
        elif key == "a":
            detail = f" > {limit:.0f}°"
        else:
            detail = f" < {limit:.0f}°, no contact"
        ax.set_title(f"({key}) {names[key]}: y = ({yi[0]:.2f}, {yi[1]:.2f}) m\n"
                     f"hitch |x3 − x4| = {hitch[i]:.1f}°{detail}\n{which} paving: {verdict}", fontsize=10)
        out[key] = {"y": yi.tolist(), "x": xi.tolist(), "hitch_deg": float(hitch[i]), "speed": float(speed[i]),
                    "external_verdict": verdict_name[int(ext[i])], "internal_verdict": verdict_name[int(inn[i])],
                    "float_contact": {k: bool(hv) for k, hv in hits.items()},
                    "distance_to_obstacle": float(dobs[i])}
    handles = [Patch(facecolor=TANK_COLOR, edgecolor="black", label="tank"),
               Patch(facecolor=TRAILER_COLOR, edgecolor="black", label="trailer"),
               Line2D([], [], color="black", lw=1.5, label="hitch"),
               Line2D([], [], color="0.2", lw=1.1, ls="--", marker=">", label="streamline of Ψ through y"),
               Patch(color=COLORS["obstacle"], label="obstacle"),
               Patch(color=COLORS["inside"], alpha=0.35, label="INSIDE"),
               Patch(color=COLORS["undecided"], alpha=0.35, label="UNDECIDED"),
               Patch(color=COLORS["outside"], alpha=0.35, label="OUTSIDE")]
    fig.legend(handles=handles, loc="lower center", ncol=8, fontsize=9, framealpha=0.9)
    fig.suptitle("Fig. 10: robot states x = γ(y) (Van der Pol scale 0.1, paper map); "
                 "(a) and (c) are not in the follow set", fontsize=12)
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return out


# ------------------------------------------------------------------ report
def _fmt_area(v: float) -> str:
    return f"{v:.4g}"


def write_markdown(results: dict, path: Path) -> None:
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
    """Write every figure and the report into folder ``out``; returns the results dict."""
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
    figures["fig11_external"], ext = fig11_external(out / "fig11_external.png", settings, progress)
    stage("Fig. 12: internal follow sets")
    figures["fig12_internal_paper_scale"], int_paper = fig12_internal(
        out / "fig12_internal_paper_scale.png", 0.1, 30.0, settings.eps_internal_paper, progress,
        "fig12_internal_paper_scale", settings, inset=((-0.95, 0.95), (-0.6, 0.6)))
    figures["fig12_internal_scale1"], _ = fig12_internal(
        out / "fig12_internal_scale1.png", 1.0, 4.0, settings.eps_internal_scale1, progress,
        "fig12_internal_scale1", settings, validate=settings.validate_scale1)
    stage("Fig. 10: configurations")
    figures["fig10_configurations"] = fig10_configurations(out / "fig10_configurations.png", settings,
                                                           ext, int_paper)
    stage("viable set")
    figures["viable_set"] = fig_viable_set(out / "viable_set.png", settings, progress)
    stage("Fig. 7: closed-loop simulation")
    figures["fig7_closed_loop"] = fig7_closed_loop(out / "fig7_closed_loop.png", settings)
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
