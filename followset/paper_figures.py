"""Drawing the paper's figures from the results :mod:`followset.paper` computes (matplotlib, Agg backend).

One ``draw_*`` function per file of :data:`followset.paper.FIGURE_FILES`; each
takes the computed result (:class:`~followset.paper.PavingResult`,
:class:`~followset.paper.ConfigurationsResult`,
:class:`~followset.paper.ClosedLoopResult`) and only draws: no paving,
tube or simulation is computed here (the streamlines of Fig. 10 are drawing aids).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .paper import (FIG7_START, ClosedLoopResult, ConfigurationPanel, ConfigurationsResult, PaperSettings,
                    PavingResult, ValidatedRun, constraint_polygons)

__all__ = ["draw_fig7", "draw_fig10", "draw_fig11", "draw_fig12", "draw_viable_set", "draw_robot",
           "streamline", "TANK_COLOR", "TRAILER_COLOR"]

TANK_COLOR = "#1f4fd8"
TRAILER_COLOR = "#d61fd6"

#: Fig. 11 runs: colour and legend text of each validated tube
FIG11_STYLES = {"spiral_from_(1,0)": ("#d62728", "tube from (1, 0)"),
                "spiral_from_(-1,0)": ("#00b7c7", "tube from (−1, 0)"),
                "limit_cycle": ("#0044ff", "limit-cycle tube")}
FIG12_STYLES = {"limit_cycle": ("#0044ff", "limit-cycle tube (hitch ≤ 70°)")}

FIG10_NAMES = {"a": "internal collision", "b": "safe", "c": "collision with the obstacle"}


# ------------------------------------------------------------------ helpers
def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path, **kwargs) -> None:
    plt = _pyplot()
    fig.savefig(path, dpi=100, **kwargs)
    plt.close(fig)


def streamline(field, y0, length: float, n: int = 120) -> np.ndarray:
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
    if constraint_polygons(paving.constraints):
        h.append(Patch(facecolor=COLORS["obstacle"], edgecolor="black", label="obstacle"))
    return h + list(extra)


def draw_robot(ax, robot, xi, alpha=0.85, lw=0.7, zorder=5) -> None:
    """The trailer, the tank (filled polygons) and the hitch of state xi (5,) on an axes."""
    from matplotlib.patches import Polygon
    parts = robot.parts(xi)
    ax.add_patch(Polygon(parts["trailer"], closed=True, facecolor=TRAILER_COLOR, edgecolor="black",
                         lw=lw, alpha=alpha, zorder=zorder))
    ax.add_patch(Polygon(parts["tank"], closed=True, facecolor=TANK_COLOR, edgecolor="black",
                         lw=lw, alpha=alpha, zorder=zorder))
    h = parts["hitch"]
    ax.plot(h[:, 0], h[:, 1], color="black", lw=1.2, zorder=zorder + 1)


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


def _draw_runs(ax, runs: dict[str, ValidatedRun], styles: dict) -> list:
    """Draw each validated run's tubes, start and first proven violation; returns the legend handles."""
    from matplotlib.lines import Line2D
    extra = []
    for name, run in runs.items():
        summ, tubes = run.summary, run.tubes
        color, what = styles[name]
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
    return extra


# ------------------------------------------------------------------ Fig. 11
def draw_fig11(path: Path, res: PavingResult) -> None:
    """External follow set, validated tubes and the limit cycle (:func:`followset.paper.compute_fig11`)."""
    from matplotlib.lines import Line2D
    plt = _pyplot()
    paving, cyc = res.paving, res.cycle
    fig, ax = plt.subplots(figsize=(8.6, 9.4))
    paving.plot(ax=ax, legend=False)
    extra = _draw_runs(ax, res.runs, FIG11_STYLES)
    ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=0.8, ls="--", zorder=7)
    extra.append(Line2D([], [], color="black", lw=0.8, ls="--", label="limit cycle of Ψ (float RK4)"))
    st = res.runs["limit_cycle"].summary["status"]
    ax.set_title(f"Fig. 11: external follow set, paper map, Van der Pol scale 0.1\n"
                 f"eps = {paving.eps:g} m: {res.entry['seconds']:.1f} s here (paper: < 90 s); limit cycle {st}",
                 fontsize=11)
    ax.legend(handles=_paving_legend_handles(paving) + extra, loc="upper center", fontsize=8, framealpha=0.92,
              bbox_to_anchor=(0.5, -0.07), ncol=2)
    fig.tight_layout()
    _save(fig, path, bbox_inches="tight")


# ------------------------------------------------------------------ Fig. 12
def _draw_inset(ax, paving, inset) -> None:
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


def draw_fig12(path: Path, res: PavingResult, inset: tuple | None = None) -> None:
    """Internal follow set (:func:`followset.paper.compute_fig12`); ``inset`` ((x0, x1), (y0, y1)): a zoom."""
    from matplotlib.lines import Line2D
    plt = _pyplot()
    paving, cyc, scale = res.paving, res.cycle, res.entry["scale"]
    fig, ax = plt.subplots(figsize=(8.0, 8.9))
    paving.plot(ax=ax, legend=False)
    extra = _draw_runs(ax, res.runs, FIG12_STYLES)
    status = f"; limit cycle {res.runs['limit_cycle'].summary['status']}" if "limit_cycle" in res.runs else ""
    ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=0.9, ls="--", zorder=7)
    extra.append(Line2D([], [], color="black", lw=0.9, ls="--", label="limit cycle of Ψ (float RK4)"))
    if inset is not None:
        _draw_inset(ax, paving, inset)
    ax.set_title(f"Fig. 12: internal follow set, hitch |x3 − x4| ≤ 70°, Van der Pol scale {scale:g}\n"
                 f"eps = {res.entry['eps']:g} m: {res.entry['seconds']:.2f} s here (paper: 2 min){status}\n"
                 f"OUTSIDE {paving.outside_area:.3g} m², UNDECIDED {paving.undecided_area:.3g} m², "
                 f"INSIDE {paving.inside_area:.4g} m²", fontsize=10)
    ax.legend(handles=_paving_legend_handles(paving) + extra, loc="upper center", fontsize=8,
              framealpha=0.92, bbox_to_anchor=(0.5, -0.07), ncol=2)
    fig.tight_layout()
    _save(fig, path, bbox_inches="tight")


# ------------------------------------------------------------------ viable set
def draw_viable_set(path: Path, res: PavingResult) -> None:
    """The viable set V over its follow set (:func:`followset.paper.compute_viable_set`)."""
    from matplotlib.patches import Patch
    plt = _pyplot()
    paving, V, cyc = res.paving, res.viable, res.cycle
    v = res.entry["viable"]
    fig, ax = plt.subplots(figsize=(8.2, 8.8))
    paving.plot(ax=ax, legend=False)
    V.plot(ax, alpha=0.55)
    ax.plot(cyc[:, 0], cyc[:, 1], color="black", lw=1.0, label="limit cycle of Ψ")
    ax.set_title(f"Viable set V ⊂ follow set (obstacle, workspace, hitch ≤ 70°), paper map\n"
                 f"V = {V.area:.0f} m² of {paving.inside_area:.0f} m² INSIDE, {v['seconds']:.1f} s; "
                 f"limit cycle in V: {v['cycle_in_V']}", fontsize=10)
    handles = _paving_legend_handles(paving, extra=[
        Patch(color="#1f4fff", alpha=0.55, label="viable set V (flow provably stays in INSIDE)")])
    handles += [h for h in ax.get_lines() if not h.get_label().startswith("_")]
    ax.legend(handles=handles, loc="upper center", fontsize=8, framealpha=0.92,
              bbox_to_anchor=(0.5, -0.07), ncol=2)
    fig.tight_layout()
    _save(fig, path, bbox_inches="tight")


# ------------------------------------------------------------------ Fig. 7
def _fig7_trajectory_axes(ax, loop: ClosedLoopResult, sel, every: float, sim_dt: float) -> None:
    """Cycle, tank and trailer paths, the robot every ``every`` seconds, the start."""
    tank = loop.x[:, :2]
    ax.plot(loop.cycle[:, 0], loop.cycle[:, 1], color="black", lw=1.0, ls="--", zorder=2)
    ax.plot(tank[sel, 0], tank[sel, 1], color=TANK_COLOR, lw=1.0, zorder=3)
    ax.plot(loop.y[sel, 0], loop.y[sel, 1], color=TRAILER_COLOR, lw=1.4, zorder=4)
    step = max(1, int(round(every / sim_dt)))
    for i in range(0, len(loop.t[sel]), step):
        draw_robot(ax, loop.robot, loop.x[i])
    ax.plot(*loop.y[0], marker="o", color="black", ms=5, zorder=7)
    ax.set_aspect("equal")
    ax.set_xlabel("$y_1$, $x_1$ [m]")
    ax.set_ylabel("$y_2$, $x_2$ [m]")
    ax.grid(alpha=0.3)


def _fig7_convergence_axes(ax, loop: ClosedLoopResult, sim_dt: float) -> None:
    """Tracking error, distance to the cycle and the error dynamics' envelope (1 + t)·e^(−t)·|e(0)|."""
    t, err, dist = loop.t, loop.tracking_error, loop.distance
    ax.semilogy(t, np.maximum(err, 1e-12), color="#2ca02c", label="tracking error |ẏ − Ψ(y)| [m/s]")
    ax.semilogy(loop.t_distance, np.maximum(dist, 1e-12), color="black", label="distance of y to the limit cycle [m]")
    ax.semilogy(t, np.maximum(err[0] * (1 + t) * np.exp(-t), 1e-12), color="#2ca02c", ls=":",
                label="(1 + t)·e^(−t)·|e(0)|: the double pole at −1")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("[m/s], [m]")
    ax.grid(alpha=0.3, which="both")
    ax.set_ylim(1e-7, 10 ** math.ceil(math.log10(max(err.max(), dist.max(), 1e-6))))
    ax.set_title(f"convergence: error dynamics ë + 2ė + e = 0\n(floor ≈ RK4 error of dt = {sim_dt:g} s); "
                 f"max hitch angle {loop.hitch_deg.max():.0f}°", fontsize=10)
    ax.set_box_aspect(0.9)
    ax.legend(loc="upper right", fontsize=8)


def draw_fig7(path: Path, loop: ClosedLoopResult, settings: PaperSettings) -> None:
    """The closed loop (:func:`followset.paper.compute_fig7`): full run, zoom on the start, convergence."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    plt = _pyplot()
    t, err, dist = loop.t, loop.tracking_error, loop.distance
    fig = plt.figure(figsize=(15.5, 7.4))
    gs = fig.add_gridspec(1, 3, width_ratios=[1.0, 0.5, 0.95])
    ax_full = fig.add_subplot(gs[0, 0])
    ax_zoom = fig.add_subplot(gs[0, 1])
    ax_err = fig.add_subplot(gs[0, 2])

    zoom_t, zoom_every = min(2.0, settings.sim_t_end), 0.4
    zoom = t <= zoom_t + 1e-9
    _fig7_trajectory_axes(ax_full, loop, slice(None), settings.snapshot_every, settings.sim_dt)
    _fig7_trajectory_axes(ax_zoom, loop, zoom, zoom_every, settings.sim_dt)
    zx = np.concatenate([loop.x[zoom, :2], loop.y[zoom]])
    lo, hi = zx.min(axis=0) - 1.0, zx.max(axis=0) + 1.0
    ax_zoom.set_xlim(lo[0], hi[0])
    ax_zoom.set_ylim(lo[1], hi[1])
    ax_full.set_title(f"Fig. 7: closed loop a = β(z), Van der Pol (μ = 1, scale 0.1), 0-{settings.sim_t_end:g} s, "
                      f"robot every {settings.snapshot_every:g} s\nfinal |ẏ − Ψ(y)| = {err[-1]:.1e} m/s, "
                      f"final distance to the cycle {dist[-1]:.2f} m", fontsize=10)
    ax_zoom.set_title(f"zoom on the start, 0-{zoom_t:g} s\n(robot every {zoom_every:g} s): the trailer\n"
                      f"turns from x4 = {FIG7_START[3]:g} rad onto Ψ", fontsize=10)
    _fig7_convergence_axes(ax_err, loop, settings.sim_dt)
    handles = [Patch(facecolor=TANK_COLOR, edgecolor="black", label="tank"),
               Patch(facecolor=TRAILER_COLOR, edgecolor="black", label="trailer"),
               Line2D([], [], color="black", lw=1.2, label="hitch"),
               Line2D([], [], color=TANK_COLOR, lw=1, label="tank centre (x1, x2)"),
               Line2D([], [], color=TRAILER_COLOR, lw=1.4, label="trailer centre y"),
               Line2D([], [], color="black", lw=1, ls="--", label="limit cycle of Ψ"),
               Line2D([], [], color="black", marker="o", ls="none", label="start y(0)")]
    ax_full.legend(handles=handles, loc="center", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    _save(fig, path)


# ------------------------------------------------------------------ Fig. 10
def _configuration_title(panel: ConfigurationPanel, limit: float) -> str:
    verdict = panel.internal_verdict if panel.key == "a" else panel.external_verdict
    which = "internal (hitch 70°)" if panel.key == "a" else "external (paper map)"
    if panel.key == "c":
        touched = ", ".join(k for k, hv in panel.float_contact.items() if hv)
        detail = f"; {touched} touches the obstacle"
    elif panel.key == "a":
        detail = f" > {limit:.0f}°"
    else:
        detail = f" < {limit:.0f}°, no contact"
    return (f"({panel.key}) {FIG10_NAMES[panel.key]}: y = ({panel.y[0]:.2f}, {panel.y[1]:.2f}) m\n"
            f"hitch |x3 − x4| = {panel.hitch_deg:.1f}°{detail}\n{which} paving: {verdict}")


def _draw_configuration_panel(ax, panel: ConfigurationPanel, res: ConfigurationsResult) -> None:
    """One Fig. 10 panel: the paving it is judged on (faded), the streamline through y, the robot at γ(y)."""
    from matplotlib.patches import Polygon
    yi, xi = panel.y, panel.x
    pav = res.int_paving if panel.key == "a" else res.ext_paving
    half = 1.6 if panel.key == "a" else 3.0
    _clip_paving(pav, (yi[0] - half, yi[0] + half), (yi[1] - half, yi[1] + half)).plot(
        ax=ax, legend=False, obstacles=True)
    for coll in ax.collections:
        coll.set_alpha(0.35)
    stream = streamline(res.ext_paving.field, yi, 1.1 * half)
    ax.plot(stream[:, 0], stream[:, 1], color="0.2", lw=1.1, ls="--", zorder=4)
    k = int(0.85 * len(stream))
    ax.annotate("", xy=stream[k + 1], xytext=stream[k - 3],
                arrowprops=dict(arrowstyle="-|>", color="0.2", lw=1.1, mutation_scale=16), zorder=9)
    parts = res.ext_paving.robot.parts(xi)
    ax.add_patch(Polygon(parts["trailer"], closed=True, facecolor=TRAILER_COLOR, edgecolor="black",
                         lw=0.8, zorder=6))
    ax.add_patch(Polygon(parts["tank"], closed=True, facecolor=TANK_COLOR, edgecolor="black",
                         lw=0.8, zorder=6))
    ax.plot(parts["hitch"][:, 0], parts["hitch"][:, 1], color="black", lw=1.5, zorder=7)
    ax.plot(*yi, marker="o", color="white", mec="black", ms=5, zorder=8)
    ax.set_xlim(yi[0] - half, yi[0] + half)
    ax.set_ylim(yi[1] - half, yi[1] + half)
    ax.set_aspect("equal")
    ax.set_title(_configuration_title(panel, res.hitch_limit), fontsize=10)


def _fig10_legend_handles() -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from .paving import COLORS
    return [Patch(facecolor=TANK_COLOR, edgecolor="black", label="tank"),
            Patch(facecolor=TRAILER_COLOR, edgecolor="black", label="trailer"),
            Line2D([], [], color="black", lw=1.5, label="hitch"),
            Line2D([], [], color="0.2", lw=1.1, ls="--", marker=">", label="streamline of Ψ through y"),
            Patch(color=COLORS["obstacle"], label="obstacle"),
            Patch(color=COLORS["inside"], alpha=0.35, label="INSIDE"),
            Patch(color=COLORS["undecided"], alpha=0.35, label="UNDECIDED"),
            Patch(color=COLORS["outside"], alpha=0.35, label="OUTSIDE")]


def draw_fig10(path: Path, res: ConfigurationsResult) -> None:
    """The three configurations of :func:`followset.paper.compute_fig10`, one panel each."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 6.2))
    for ax, key in zip(axes, ("a", "b", "c")):
        panel = res.panels.get(key)
        if panel is None:
            ax.set_title(f"({key}) {FIG10_NAMES[key]}: no grid point found")
            ax.set_axis_off()
            continue
        _draw_configuration_panel(ax, panel, res)
    fig.legend(handles=_fig10_legend_handles(), loc="lower center", ncol=8, fontsize=9, framealpha=0.9)
    fig.suptitle("Fig. 10: robot states x = γ(y) (Van der Pol scale 0.1, paper map); "
                 "(a) and (c) are not in the follow set", fontsize=12)
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    _save(fig, path)
