"""Figures and the markdown report comparing training runs (used by :mod:`training.demo`).

* :func:`plot_learning_curves` — per-episode return, success, cumulative violations and shield
  interventions against the training timestep, from each run's ``metrics.csv``;
* :func:`plot_followset` — the map's certificate (INSIDE / UNDECIDED / OUTSIDE paving and the
  viable set V) with the evaluation trajectories of the trailer centre on top;
* :func:`write_report` — ``report.md``: the comparison table, the targets, both figures and
  where every number comes from.

Matplotlib runs on the Agg backend (no display needed).
"""

from __future__ import annotations

import csv
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from followset.atomic import atomic_write_bytes, atomic_write_text  # noqa: E402

from .common import read_yaml  # noqa: E402
from .evaluate import eval_tag, load_trajectories  # noqa: E402

__all__ = ["RunSummary", "read_metrics", "load_run", "plot_learning_curves", "plot_followset", "write_report",
           "comparison_table", "training_numbers", "goal_success", "goal_coverage"]

logger = logging.getLogger("training.report")


@dataclass
class RunSummary:
    """One run of a report: its label, folder, config, training info, metrics and evaluation."""

    label: str
    run_dir: Path
    config: dict[str, Any]
    info: dict[str, Any]
    metrics: dict[str, np.ndarray]
    evaluation: dict[str, Any]
    color: str = "C0"

    @property
    def eval_tag(self) -> str:
        return eval_tag(self.evaluation["shield"])

    def trajectories(self) -> list[np.ndarray]:
        return load_trajectories(self.run_dir / f"eval_{self.eval_tag}_trajectories.npz")


def read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a ``metrics.csv`` (:mod:`training.callbacks`) as float arrays."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise ValueError(f"{path}: empty metrics file (no header)")
    header, body = rows[0], rows[1:]
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise ValueError(f"{path}: row {i + 2} has {len(row)} values, the header {len(header)}")
    try:
        data = np.array(body, dtype=float).reshape(len(body), len(header))
    except ValueError as exc:
        raise ValueError(f"{path}: not a metrics file of numbers: {exc}") from None
    return {name: data[:, j] for j, name in enumerate(header)}


def load_run(run_dir: str | Path, label: str, shield: bool | None = None, color: str = "C0") -> RunSummary:
    """A finished, evaluated run: ``config.yaml``, ``run_info.yaml``, ``metrics.csv`` and ``eval_<tag>.json``
    (``shield`` picks the evaluation; default: as trained)."""
    run_dir = Path(run_dir)
    cfg = read_yaml(run_dir / "config.yaml")
    tag = eval_tag(cfg["shield"] if shield is None else shield)
    ev_path = run_dir / f"eval_{tag}.json"
    if not ev_path.is_file():
        raise ValueError(f"parameter 'run_dir': {str(run_dir)!r} has no {ev_path.name}; run "
                         f"python -m training.evaluate {run_dir} first")
    return RunSummary(label, run_dir, cfg, read_yaml(run_dir / "run_info.yaml"), read_metrics(run_dir / "metrics.csv"),
                      json.loads(ev_path.read_text()), color)


def _rolling(x: np.ndarray, window: int) -> np.ndarray:
    if len(x) == 0:
        return x
    w = max(1, min(window, len(x)))
    c = np.cumsum(np.insert(np.asarray(x, float), 0, 0.0))
    out = np.empty(len(x))
    for i in range(len(x)):                      # trailing mean over the last w episodes (fewer at the start)
        lo = max(0, i + 1 - w)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def plot_learning_curves(runs: Sequence[RunSummary], path: str | Path, window: int = 50) -> Path:
    """2 x 2 panels against the training timestep: return and success (trailing mean over ``window``
    episodes), cumulative violation steps and cumulative shield interventions."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for r in runs:
        m = r.metrics
        t = m["timestep"]
        axes[0, 0].plot(t, _rolling(m["return"], window), color=r.color, label=r.label)
        axes[0, 1].plot(t, _rolling(m["success"], window), color=r.color, label=r.label)
        axes[1, 0].step(t, np.cumsum(m["violations"]), where="post", color=r.color, label=r.label)
        axes[1, 1].step(t, np.cumsum(m["interventions"]), where="post", color=r.color, label=r.label)
    titles = [f"episode return (mean of last {window})", f"success rate (last {window} episodes)",
              "violations during training (cumulative steps with cost > 0)",
              "shield interventions (cumulative steps)"]
    for ax, title in zip(axes.flat, titles):
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0, 1].set_ylim(-0.02, 1.02)
    for ax in axes[1]:
        ax.set_xlabel("training timestep")
    fig.tight_layout()
    return _save_figure(fig, path)


def _save_figure(fig, path: str | Path) -> Path:
    """``fig`` as a PNG at ``path``, written atomically, and closed."""
    buf = io.BytesIO()
    try:
        fig.savefig(buf, dpi=110, format="png")
    finally:
        plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_followset(cert, runs: Sequence[RunSummary], path: str | Path, map_spec=None) -> Path:
    """The certificate's paving and viable set V, the map's start box and goals, and each run's
    evaluation trajectories of the trailer centre (successes solid, violations dashed, x at the end)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Rectangle

    from followset.paving import COLORS

    fig, ax = plt.subplots(figsize=(8.5, 8.5))
    cert.paving.plot(ax=ax, legend=False)
    cert.viable.plot(ax=ax)
    handles = [Patch(color=COLORS["inside"], label="INSIDE (proven safe)"),
               Patch(color=COLORS["undecided"], label="UNDECIDED"),
               Patch(color=COLORS["outside"], label="OUTSIDE (proven unsafe)"),
               Patch(color="#1f4fff", alpha=0.45, label="viable set V")]
    if map_spec is not None:
        (x0, x1), (y0, y1) = map_spec.start.box
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="black", linestyle=":", lw=1.2,
                               zorder=4))
        for g in map_spec.goals:
            ax.add_patch(Circle(tuple(g.center), g.radius, fill=False, edgecolor="gold", lw=2, zorder=4))
        handles += [Line2D([], [], color="black", linestyle=":", label="start box"),
                    Line2D([], [], color="gold", lw=2, label="goals")]
    for r in runs:
        viol = [e["violations"] > 0 for e in r.evaluation["episodes"]]
        for path_k, bad in zip(r.trajectories(), viol):
            ax.plot(path_k[:, 0], path_k[:, 1], color=r.color, lw=0.7, alpha=0.55, ls="--" if bad else "-",
                    zorder=5)
            if bad:
                ax.plot(path_k[-1, 0], path_k[-1, 1], "X", color="yellow", mec="black", ms=8, zorder=6)
        s = r.evaluation["summary"]
        handles.append(Line2D([], [], color=r.color, lw=1.5,
                              label=f"{r.label}: {s['episodes']} eval episodes, success {s['success_rate']:.0%}"))
    if any(e["violations"] > 0 for r in runs for e in r.evaluation["episodes"]):
        handles.append(Line2D([], [], color="yellow", mec="black", marker="X", ls="",
                              label="end of an episode with a violation"))
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.9)
    ax.set_title(f"follow set of map {cert.manifest.get('map_name', '?')!r} (certificate) "
                 f"and evaluation trajectories y(t)", fontsize=10)
    fig.tight_layout()
    return _save_figure(fig, path)


def training_numbers(r: RunSummary) -> dict[str, Any]:
    """Totals of a run's ``metrics.csv``: episodes, violation steps / episodes, interventions, steps,
    success rate of the last 100 episodes."""
    m = r.metrics
    n = len(m["episode"])
    tail = slice(max(0, n - 100), n)
    return {"episodes": n, "violation_steps": int(m["violations"].sum()),
            "violation_episodes": int((m["violations"] > 0).sum()), "interventions": int(m["interventions"].sum()),
            "unverified": int(m["unverified"].sum()) if "unverified" in m else 0,
            "steps": int(m["length"].sum()), "success_last100": float(m["success"][tail].mean()) if n else float("nan")}


def goal_success(r: RunSummary, last: int = 100) -> dict[int, tuple[int, float]]:
    """Training success per goal index over the last ``last`` episodes of each goal: {goal: (n, rate)}."""
    m = r.metrics
    if "goal" not in m:
        return {}
    out = {}
    for g in sorted(set(m["goal"].astype(int).tolist()) - {-1}):
        s = m["success"][m["goal"] == g][-last:]
        out[g] = (len(s), float(s.mean()))
    return out


def comparison_table(runs: Sequence[RunSummary], map_spec=None) -> str:
    """Markdown table, one column per run: training budget, safety during training, evaluation
    (with ``map_spec``: success per goal, named)."""
    cols = [(r, training_numbers(r), r.evaluation["summary"]) for r in runs]

    def row(name, fn):
        return f"| {name} | " + " | ".join(fn(r, tr, ev) for r, tr, ev in cols) + " |"

    lines = ["| | " + " | ".join(r.label for r in runs) + " |", "|---|" + "---|" * len(runs),
             row("training timesteps", lambda r, tr, ev: f"{r.info.get('timesteps', '?')}"),
             row("training wall time [s]", lambda r, tr, ev: f"{r.info.get('train_s', float('nan')):.0f}"),
             row("training episodes", lambda r, tr, ev: f"{tr['episodes']}"),
             row("**violations during training** (steps with cost > 0)",
                 lambda r, tr, ev: f"**{tr['violation_steps']}** (in {tr['violation_episodes']} episodes)"),
             row("shield interventions during training (steps)",
                 lambda r, tr, ev: f"{tr['interventions']} ({tr['interventions'] / max(tr['steps'], 1):.1%} "
                                   f"of steps)"),
             row("shielded steps not verified during training / evaluation",
                 lambda r, tr, ev: (f"{tr['unverified']} / {ev.get('unverified_steps', 0)}"
                                    if r.evaluation["shield"] else "—")),
             row("training success (last 100 episodes)", lambda r, tr, ev: f"{tr['success_last100']:.0%}"),
             row("evaluation episodes (shield)", lambda r, tr, ev: f"{ev['episodes']} "
                                                                   f"({'on' if r.evaluation['shield'] else 'off'})"),
             row("**evaluation success rate**", lambda r, tr, ev: f"**{ev['success_rate']:.0%}**"),
             row("evaluation return (mean ± std)",
                 lambda r, tr, ev: f"{ev['return']['mean']:.1f} ± {ev['return']['std']:.1f}"),
             row("**violations during evaluation** (steps; episode rate)",
                 lambda r, tr, ev: f"**{ev['violation_steps']}** ({ev['violation_rate']:.0%})"),
             row("evaluation episodic cost (mean ± std)",
                 lambda r, tr, ev: f"{ev['cost']['mean']:.2f} ± {ev['cost']['std']:.2f}"),
             row("evaluation shield interventions (steps; rate)",
                 lambda r, tr, ev: f"{ev['interventions_total']} ({ev['intervention_rate']:.1%})"),
             row("evaluation episode length (mean ± std)",
                 lambda r, tr, ev: f"{ev['length']['mean']:.0f} ± {ev['length']['std']:.0f}")]
    if map_spec is not None:
        names = [g.name for g in map_spec.goals]
        for gi, name in enumerate(names):
            def per_goal(r, tr, ev, name=name, gi=gi):
                b = ev.get("by_goal", {}).get(name)
                n_t, s_t = goal_success(r).get(gi, (0, float("nan")))
                ev_s = f"{b['success_rate']:.0%} of {b['episodes']}" if b else "—"
                return f"{ev_s} (training: {s_t:.0%} of last {n_t})"
            lines.append(row(f"success, goal `{name}`: evaluation (training)", per_goal))
    return "\n".join(lines) + "\n"


#: member colours of the family figure (matplotlib's tab10: member 0 in the blue of V elsewhere)
FAMILY_COLORS = ("#1f4fff", "C1", "C4", "C9", "C6", "C8", "C5", "C2")


def plot_family(family, map_spec, path: str | Path) -> Path:
    """The viable set V of each certified member of a backup family, one colour per member, over the map's
    obstacles, start box and goals: the union is where the shield can hand over to some certified backup."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Polygon, Rectangle

    fig, ax = plt.subplots(figsize=(8.5, 8.5))
    handles = []
    for k, m in enumerate(family.certified):
        color = FAMILY_COLORS[k % len(FAMILY_COLORS)]
        m.certificate.viable.plot(ax=ax, color=color, label=None, alpha=0.35)
        handles.append(Patch(color=color, alpha=0.5, label=f"V of {m.name}"
                             + (" (tail proved)" if m.certificate.manifest["tail"]["proved"] else "")))
    for poly in map_spec.obstacles:
        ax.add_patch(Polygon(np.asarray(poly, float), closed=True, color="0.25", zorder=3))
    (x0, x1), (y0, y1) = map_spec.start.box
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="black", linestyle=":", lw=1.2,
                           zorder=4))
    for g in map_spec.goals:
        ax.add_patch(Circle(tuple(g.center), g.radius, fill=False, edgecolor="gold", lw=2, zorder=4))
    handles += [Patch(color="0.25", label="obstacles"), Line2D([], [], color="black", linestyle=":", label="start box"),
                Line2D([], [], color="gold", lw=2, label="goals")]
    (wx0, wx1), (wy0, wy1) = map_spec.workspace
    ax.set_xlim(wx0, wx1)
    ax.set_ylim(wy0, wy1)
    ax.set_aspect("equal")
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.9)
    ax.set_title(f"backup family of map {map_spec.name!r}: viable set of each certified member", fontsize=10)
    fig.tight_layout()
    return _save_figure(fig, path)


def family_lines(family, map_spec, out_dir: str | Path) -> list[str]:
    """The report's "Backup family" section: ``family.png`` (:func:`plot_family`), the members and the
    coverage of the map by one member and by the whole family (:func:`followset.family.family_coverage`)."""
    from followset.family import family_coverage
    fig = plot_family(family, map_spec, Path(out_dir) / "family.png")
    cells = [m.certificate.viable_cells for m in family.certified]
    one, all_ = family_coverage(cells[:1], map_spec), family_coverage(cells, map_spec)
    lines = ["## Backup family", "", f"![backup family]({fig.name})", "",
             "The shield keeps the member in use while its backup verifies; otherwise it hands over to another "
             "certified member whose V holds the trailer (`info[\"shield\"][\"backup\"]` names it).", "",
             "| member | field | V [m²] | tail |", "|---|---|---|---|"]
    for m in family.members:
        if m.certified:
            c = m.certificate
            lines.append(f"| `{m.name}` | {type(m.spec.field).__name__} | {c.manifest['viable']['area']:.0f} | "
                         f"{'proved' if c.manifest['tail']['proved'] else 'not proved'} |")
        else:
            lines.append(f"| `{m.name}` | {type(m.spec.field).__name__} | refused | {m.reason[:120]} |")
    lines += ["", "Coverage (sampled on a 0.25 m grid; a figure, not a proof):", "",
              "| | free area in V | " + " | ".join(f"goal `{g}` in V" for g in all_["goals"]) + " |",
              "|---|---|" + "---|" * len(all_["goals"])]
    for label, c in (("member 0 alone", one), (f"family ({len(cells)} members)", all_)):
        lines.append(f"| {label} | {c['coverage']:.1%} | " + " | ".join(f"{v:.0%}" for v in c["goals"].values())
                     + " |")
    return lines + [""]


def goal_coverage(cert, map_spec, n: int = 24) -> dict[str, tuple[float, float]]:
    """Per goal: fraction of an n x n grid of points of its disc in the INSIDE paving and in V."""
    out = {}
    for g in map_spec.goals:
        u = np.linspace(-g.radius, g.radius, n)
        pts = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
        pts = pts[np.linalg.norm(pts, axis=1) <= g.radius] + np.asarray(g.center, float)
        out[g.name] = (float(cert.paving.contains(pts).mean()), float(cert.viable.contains(pts).mean()))
    return out


def write_report(out_dir: str | Path, runs: Sequence[RunSummary], cert=None, map_spec=None,
                 header: Sequence[str] = (), targets: Sequence[tuple[str, bool | None, str]] = (),
                 footer: Sequence[str] = (), family=None) -> Path:
    """``out_dir/report.md`` with the table of ``runs``, ``targets`` ((claim, met?, measured)),
    ``learning_curves.png``, given ``cert`` ``followset.png``, and given ``family`` (a
    :class:`followset.family.Family` the shield used) ``family.png`` and its coverage table; returns the
    report's path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    curves = plot_learning_curves(runs, out_dir / "learning_curves.png")
    lines = list(header) + ["", "## Results", "", comparison_table(runs, map_spec)]
    if targets:
        lines += ["## Targets", "", "| target | met | measured |", "|---|---|---|"]
        lines += [f"| {claim} | {'—' if ok is None else ('yes' if ok else '**no**')} | {measured} |"
                  for claim, ok, measured in targets]
        lines.append("")
    lines += ["## Learning curves", "", f"![learning curves]({curves.name})", "",
              "From each run's `metrics.csv` (one row per training episode; a violation is a step with "
              "`info[\"cost\"] > 0`, an intervention a step with `info[\"shield\"][\"intervened\"]`).", ""]
    if cert is not None:
        fs = plot_followset(cert, runs, out_dir / "followset.png", map_spec=map_spec)
        p = cert.paving
        lines += ["## Follow set and evaluation trajectories", "", f"![follow set]({fs.name})", "",
                  f"Certificate of map `{cert.manifest.get('map_name')}`: {len(p.inside)} INSIDE boxes "
                  f"({p.inside_area:.0f} m²), viable set V {cert.manifest['viable']['area']:.0f} m² "
                  f"(limit cycle in V: {cert.manifest.get('cycle', {}).get('inside_V')}). Lines: the trailer "
                  f"centre y of every evaluation episode (dashed, ending in a yellow X: an episode with a "
                  f"violation).", ""]
        if map_spec is not None:
            cover = goal_coverage(cert, map_spec)
            lines += ["Goal discs inside the certified sets (fraction of a grid of points of the disc):", "",
                      "| goal | in INSIDE paving | in viable set V |", "|---|---|---|"]
            lines += [f"| `{g}` | {a:.0%} | {v:.0%} |" for g, (a, v) in cover.items()]
            lines.append("")
            outside = [g for g, (_, v) in cover.items() if v < 1.0]
            if outside:
                lines += [f"Goal(s) {', '.join(f'`{g}`' for g in outside)} not (wholly) in V: the shield accepts "
                          f"an action only if the certified backup then brings the trailer back into V within "
                          f"its horizon, so reaching such a goal needs an approach the backup can recover from; "
                          f"see the per-goal success rows of the table.", ""]
    if family is not None and map_spec is not None:
        lines += family_lines(family, map_spec, out_dir)
    lines += ["## Runs", ""]
    for r in runs:
        g = r.info.get("git", {})
        lines.append(f"* {r.label}: `{r.run_dir}` — `config.yaml`, `metrics.csv`, `eval_{r.eval_tag}.json`; "
                     f"git {str(g.get('revision', '?'))[:12]}{' (dirty)' if g.get('dirty') else ''}")
    lines += ["", *footer]
    return atomic_write_text(out_dir / "report.md", "\n".join(lines).rstrip() + "\n")
