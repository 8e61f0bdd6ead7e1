"""``followset`` command line: compute and draw follow sets.

    followset demo [--out DIR]            the paper's follow sets (Fig. 11 / Fig. 12 analogs)
    followset pave --problem paper [...]  one paving, saved (.npz) and drawn (.png)
    followset paper [--out DIR] [--fast]  the paper end to end: Fig. 7, 10, 11, 12 + results.json/.md

    followset validate MAP --y0 Y1 Y2 --t-end T  a validated trajectory (exit 0/3/4 below)
    followset certify MAP -o MAP.cert       a map's safety certificate
    followset verify MAP.cert --map MAP     re-check it (exit 0 valid, 3 not this map,
                                            4 file altered, 5 re-evaluation failed)

Exit codes: 0 success (validate: VALIDATED), 1 a computation or input error
(bad map, formula or file, an unwritable output), 2 bad arguments, 3 validate:
VIOLATED, 4 validate: UNKNOWN (also when the validated tube blows up), 6 a work
budget was reached (--max-boxes, --time-limit), 130 interrupted (Ctrl-C).
Every failure is one line on stderr, ``followset <command>: error: <message>``
(with -v, unexpected errors also log their traceback).

validate: a start outside the map's workspace is VIOLATED at t = 0 (the robot is
already out); a start beyond ±1e12 m or a horizon beyond 1e6 s is a bad argument.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import math
import sys
import time
from pathlib import Path

from .atomic import atomic_write_bytes, atomic_write_text, check_writable
from .budget import EXIT_BUDGET, BudgetExceeded, work_budget

log = logging.getLogger("followset")

#: largest value of a length flag (--eps, --half-width, --cell-size, a --y0 coordinate) [m]: the
#: engine's coordinate bound followset.sivia.MAX_COORD (a copy, so that --help need not import numpy)
MAX_LENGTH = 1e12
#: longest --t-end [s] of validate (the integrator also bounds t_end / dt)
MAX_T_END = 1e6
#: default --max-boxes: far above any default run (the paper map at eps 0.05 evaluates ~5e4 boxes)
#: and a few minutes of SIVIA work at most
DEFAULT_MAX_BOXES = 5_000_000
EXIT_INTERRUPTED = 130

EPILOG = (f"exit codes: 0 success / VALIDATED, 1 computation or input error, 2 bad arguments, "
          f"3 VIOLATED, 4 UNKNOWN, {EXIT_BUDGET} work budget reached (--max-boxes, --time-limit), "
          f"{EXIT_INTERRUPTED} interrupted")


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``followset validate: error: argument --y0: ... (see --help)``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def _one_line(text) -> str:
    return " ".join(str(text).split())


def _problem(name: str, hitch: bool):
    from .maps import internal_problem, paper_problem
    if name == "paper":
        return paper_problem(hitch_bound=hitch)
    if name == "internal":
        return internal_problem(scale=1.0, half_width=4.0)
    if name == "internal-paper-scale":
        return internal_problem(scale=0.1, half_width=30.0)
    raise ValueError(f"--problem: unknown problem {name!r}")


def _number_arg(name: str, ok, wants: str, convert=float):
    """argparse type: a number for which ``ok(v)`` holds (finite is always required); the error names
    the option, what it wants and the text given."""
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {wants}, got {text!r}") from None
        if not (math.isfinite(v) and ok(v)):
            raise argparse.ArgumentTypeError(f"{name} must be {wants}, got {text!r}")
        return convert(v)
    return parse


def _positive_float(name, upper: float = MAX_LENGTH):
    bound = f" and <= {upper:g}" if math.isfinite(upper) else ""
    return _number_arg(name, lambda v: 0 < v <= upper, f"a finite number > 0{bound}")


def _nonneg_float(name):
    return _number_arg(name, lambda v: 0 <= v <= MAX_LENGTH, f"a finite number >= 0 and <= {MAX_LENGTH:g}")


def _coordinate(name: str):
    """A finite coordinate within ±MAX_LENGTH [m]."""
    return _number_arg(name, lambda v: abs(v) <= MAX_LENGTH, f"a finite coordinate within ±{MAX_LENGTH:g} m")


def _count(name: str):
    """A whole number >= 1 (``5e6`` accepted)."""
    return _number_arg(name, lambda v: v >= 1 and v == int(v), "a whole number >= 1", convert=int)


def _draw(paving, path: Path, title: str, overlay=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    paving.plot(ax=ax, title=title, legend=False)
    if overlay is not None:
        overlay(ax)
    from matplotlib.patches import Patch
    from .paving import COLORS
    handles = [Patch(color=COLORS["inside"], label="INSIDE (proven safe)"),
               Patch(color=COLORS["undecided"], label="UNDECIDED"),
               Patch(color=COLORS["outside"], label="OUTSIDE (proven unsafe)")]
    if any(getattr(c, "polygons", ()) for c in paving.constraints):
        handles.append(Patch(color=COLORS["obstacle"], label="obstacle"))
    handles += [h for h in ax.get_lines() if not h.get_label().startswith("_")]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9)
    fig.tight_layout()
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())  # rendered first: a failing write leaves the old figure intact


def _limit_cycle_overlay(field, n_periods: float = 1.0):
    """A function drawing Ψ's limit cycle (:meth:`~followset.fields.VectorField.limit_cycle`) on an axes,
    or None when the field has no known cycle (a :class:`~followset.fields.SympyField`)."""
    try:
        if field.cycle_point() is None:
            return None
    except ValueError as exc:   # a map's field with a non-finite period: draw the paving without it
        log.warning("limit cycle not drawn: %s", exc)
        return None

    def overlay(ax):
        pts = field.limit_cycle(n_periods)   # at most ~1e5 RK4 steps whatever the map's period
        ax.plot(pts[:, 0], pts[:, 1], color="black", lw=1.2, label="limit cycle of Ψ")
    return overlay


def cmd_demo(args) -> int:
    from .sivia import follow_set
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    jobs = [("external_paper_map", "paper", False, args.eps_external,
             "External follow set, paper map (Fig. 11 analog)"),
            ("internal_scale1", "internal", False, args.eps_internal,
             "Internal follow set, hitch ≤ 70°, Van der Pol scale 1 (Fig. 12 analog)")]
    check_writable(out / "results.json")
    for key, prob, hitch, eps, title in jobs:
        kw = _problem(prob, hitch)
        t0 = time.perf_counter()
        paving = follow_set(eps=eps, progress=args.progress, **kw)
        secs = time.perf_counter() - t0
        paving.save(out / f"{key}.npz")
        _draw(paving, out / f"{key}.png", f"{title}\neps = {eps}, {secs:.2f} s",
              overlay=_limit_cycle_overlay(kw["field"]))
        results[key] = {"seconds": secs, **paving.summary()}
        log.info("%s: %s in %.2f s -> %s", key, paving, secs, out / f"{key}.png")
    atomic_write_text(out / "results.json", json.dumps(results, indent=2))
    print(f"follow sets written to {out.resolve()} (results.json, *.png, *.npz)")
    return 0


def _field_option(text: str):
    """--field: a JSON object such as '{"type": "VanDerPol", "scale": 0.1}'."""
    from .fields import field_from_dict
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"--field must be a JSON object, got {text!r} ({exc})") from None
    try:
        return field_from_dict(d)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--field: {exc}") from None


def _map_problem(args) -> tuple[dict, str]:
    """follow_set keyword arguments from --problem or a map (name or file) and the options."""
    if args.map is None:
        return _problem(args.problem, args.hitch), args.problem
    from .constraints import HitchAngle, Obstacles, Workspace
    from .mapspec import load_map
    spec = load_map(args.map)
    kw = spec.problem()
    keep = []
    for c in kw["constraints"]:
        if isinstance(c, Obstacles) and args.no_obstacles:
            continue
        if isinstance(c, Workspace) and args.no_workspace:
            continue
        if isinstance(c, HitchAngle) and args.no_hitch:
            continue
        keep.append(c)
    kw["constraints"] = keep
    if args.field is not None:
        kw["field"] = args.field
    return kw, spec.name


def cmd_pave(args) -> int:
    from .sivia import follow_set
    out = Path(args.out)
    for path in (out.with_suffix(".npz"), out.with_suffix(".png")):
        check_writable(path)  # before the computation, not after it
    kw, name = _map_problem(args)
    paving = follow_set(eps=args.eps, progress=args.progress, **kw)
    npz = paving.save(out.with_suffix(".npz"))
    _draw(paving, out.with_suffix(".png"), f"{name}, eps = {args.eps}",
          overlay=_limit_cycle_overlay(kw["field"]))
    print(json.dumps({"paving": str(npz), "figure": str(out.with_suffix('.png')), **paving.summary()},
                     indent=2))
    return 0


def cmd_validate(args) -> int:
    """Exit 0 VALIDATED, 3 VIOLATED, 4 UNKNOWN."""
    import numpy as np
    from .validated import validate_trajectory
    kw, name = _map_problem(args)
    y0 = np.array(args.y0, dtype=float)
    if np.max(np.abs(y0)) + args.half_width > MAX_LENGTH:
        raise ValueError(f"--y0 {args.y0[0]:g} {args.y0[1]:g} with --half-width {args.half_width:g}: the start box "
                         f"reaches beyond ±{MAX_LENGTH:g} m")
    box = np.stack([y0 - args.half_width, y0 + args.half_width], axis=1)
    res = validate_trajectory(kw["field"], box, args.t_end, kw["robot"], kw["constraints"])
    report = {"map": name, "y0": args.y0, "half_width": args.half_width, "t_end": args.t_end,
              "status": res.status.value, "first_violation_time": res.first_violation_time,
              "first_unknown_time": res.first_unknown_time, "tube_boxes": int(len(res.tube.boxes)),
              "final_width": res.tube.final_width, "seconds": res.tube.seconds,
              "t_reached": res.t_reached, "blowup": res.blowup}
    if res.blowup and res.status.value == "UNKNOWN":
        log.warning("validate: the tube blew up (%s): UNKNOWN from t = %.6g s on", res.blowup, res.t_reached)
    print(json.dumps(report, indent=2))
    return {"VALIDATED": 0, "VIOLATED": 3, "UNKNOWN": 4}[res.status.value]


def _out_dir(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("--out must be a folder path, got an empty string")
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(f"--out must be a folder, {text!r} is an existing file")
    return text


def cmd_paper(args) -> int:
    from .paper import PaperSettings, make_paper
    overrides = {k: v for k, v in (("eps_external", args.eps_external),
                                   ("eps_internal_paper", args.eps_internal_paper),
                                   ("eps_internal_scale1", args.eps_internal_scale1)) if v is not None}
    settings = PaperSettings.fast(**overrides) if args.fast else PaperSettings(**overrides)
    progress = args.progress if args.progress is not None else (sys.stderr.isatty() or None)
    results = make_paper(args.out, settings, progress=progress)
    print(f"paper figures written to {Path(args.out).resolve()} in {results['total_seconds']:.1f} s "
          f"(results.json, results.md, {len(results['files']) - 2} PNG)")
    return 0


def cmd_certify(args) -> int:
    from .certificate import certify
    from .mapspec import load_map
    check_writable(args.output)  # before the computation, not after it
    spec = load_map(args.map)
    if args.family:
        from .family import certify_family, family_coverage
        fam = certify_family(spec, eps=args.eps, cell_size=args.cell_size, workers=args.jobs,
                             ray_address=args.ray, progress=args.progress)
        out = fam.save(args.output)
        cov = family_coverage([m.certificate.viable_cells for m in fam.certified], spec, resolution=0.5)
        print(json.dumps({"family": str(out), "map": spec.name, "map_sha256": fam.map_sha256,
                          "members": [{"name": m.name, "certified": m.certified,
                                       "viable_area": m.certificate.manifest["viable"]["area"] if m.certified
                                       else 0.0,
                                       "tail_proved": bool(m.certified and m.certificate.manifest["tail"]["proved"]),
                                       "reason": m.reason[:300]} for m in fam.members],
                          "coverage": round(cov["coverage"], 4),
                          "goals": {k: round(v, 4) for k, v in cov["goals"].items()}}, indent=2))
        return 0
    cert = certify(spec, eps=args.eps, cell_size=args.cell_size, progress=args.progress)
    out = cert.save(args.output)
    m = cert.manifest
    print(json.dumps({"certificate": str(out), "map": spec.name, "map_sha256": m["map_sha256"],
                      "inside_area": cert.paving.inside_area, "viable_area": m["viable"]["area"],
                      "cycle_inside_V": m["cycle"].get("inside_V"), "seconds": m["seconds"]}, indent=2))
    return 0


def cmd_verify(args) -> int:
    from .certificate import CertificateError, verify
    from .family import Family, is_family_file, verify_family
    from .mapspec import load_map
    spec = load_map(args.map)
    try:
        if is_family_file(args.certificate):
            report = verify_family(Family.load(args.certificate, spec), spec, str(args.certificate))
        else:
            report = verify(args.certificate, spec)
    except CertificateError as exc:
        print(f"followset verify: REJECTED: {exc}", file=sys.stderr)
        return exc.code
    print(json.dumps(report, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="followset", description=__doc__, epilog=EPILOG,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="compute and draw the paper's follow sets")
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument("--eps-external", type=_positive_float("--eps-external"), default=0.05,
                   help="SIVIA precision for the paper map [m] (default 0.05)")
    d.add_argument("--eps-internal", type=_positive_float("--eps-internal"), default=0.005,
                   help="SIVIA precision for the internal case [m] (default 0.005)")
    d.add_argument("--progress", action="store_true", default=None, help="show a progress bar")
    d.set_defaults(func=cmd_demo)

    def map_options(sp_):
        sp_.add_argument("map", nargs="?", default=None,
                         help="map: built-in name (paper, harbor, islands:<seed>) or JSON file; "
                              "without it, --problem picks a built-in problem")
        sp_.add_argument("--problem", choices=["paper", "internal", "internal-paper-scale"], default="paper",
                         help="built-in problem when no map is given (default paper)")
        sp_.add_argument("--hitch", action="store_true", help="--problem paper: add the 70° hitch bound")
        sp_.add_argument("--field", type=_field_option, default=None,
                         help='override the map\'s field, JSON: \'{"type": "VanDerPol", "scale": 0.1}\'')
        sp_.add_argument("--no-obstacles", action="store_true", help="drop the map's obstacles")
        sp_.add_argument("--no-workspace", action="store_true", help="drop the workspace bound")
        sp_.add_argument("--no-hitch", action="store_true", help="drop the map's hitch bound")

    def budget_options(sp_):
        sp_.add_argument("--max-boxes", type=_count("--max-boxes"), default=DEFAULT_MAX_BOXES,
                         help=f"most boxes a paving (or a tube, a viable set's cells) may use "
                              f"(default {DEFAULT_MAX_BOXES:g}); reached: exit {EXIT_BUDGET}")
        sp_.add_argument("--time-limit", type=_positive_float("--time-limit", upper=math.inf), default=None,
                         metavar="SECONDS", help=f"wall-clock limit (default none); reached: exit {EXIT_BUDGET}")

    p = sub.add_parser("pave", help="compute one follow set, save it (.npz) and draw it (.png)", epilog=EPILOG)
    map_options(p)
    budget_options(p)
    p.add_argument("--eps", type=_positive_float("--eps"), default=0.05, help="SIVIA precision [m]")
    p.add_argument("--out", default="out/paving", help="output path without suffix")
    p.add_argument("--progress", action="store_true", default=None, help="show a progress bar")
    p.set_defaults(func=cmd_pave)

    v = sub.add_parser("validate", help="validate the Ψ-flow from a point (or small box) on a map; "
                                        "exit 0 VALIDATED, 3 VIOLATED, 4 UNKNOWN", epilog=EPILOG)
    map_options(v)
    budget_options(v)
    v.add_argument("--y0", type=_coordinate("--y0"), nargs=2, required=True, metavar=("Y1", "Y2"),
                   help="start of the trailer centre [m] (outside the map's workspace: VIOLATED)")
    v.add_argument("--half-width", type=_nonneg_float("--half-width"), default=0.0,
                   help="half-width of the start box [m] (default 0: a point)")
    v.add_argument("--t-end", type=_positive_float("--t-end", upper=MAX_T_END), required=True,
                   help=f"horizon [s] (at most {MAX_T_END:g})")
    v.set_defaults(func=cmd_validate)

    c = sub.add_parser("certify", help="build a map's safety certificate (follow set, viable set, "
                                       "validated limit cycle)", epilog=EPILOG)
    c.add_argument("map", help="map: built-in name or JSON file")
    budget_options(c)
    c.add_argument("-o", "--output", required=True, help="certificate file to write (.cert)")
    c.add_argument("--eps", type=_positive_float("--eps"), default=0.1, help="SIVIA precision [m] (0.1)")
    c.add_argument("--cell-size", type=_positive_float("--cell-size"), default=0.5,
                   help="viable-set cell size [m] (0.5)")
    c.add_argument("--progress", action="store_true", default=None, help="show progress bars")
    c.add_argument("--family", action="store_true",
                   help="certify every member of the map's backup family (its 'family' list) into one family "
                        "file, members in parallel")
    c.add_argument("--jobs", type=_count("--jobs"), default=None,
                   help="--family: local worker processes (default: the cores)")
    c.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="--family: run the members on this Ray cluster (needs the 'ray' extra)")
    c.set_defaults(func=cmd_certify)

    w = sub.add_parser("verify", help="re-check a certificate (or a family file, every member) from scratch "
                                      "against its map; exit 0 valid, "
                                      "3 not this map, 4 file altered, 5 re-evaluation failed")
    w.add_argument("certificate", help="certificate file")
    w.add_argument("--map", required=True, help="the map it must certify (name or JSON file)")
    w.set_defaults(func=cmd_verify)

    q = sub.add_parser("paper", help="reproduce the paper end to end (Fig. 7, 10, 11, 12 and a timing report)",
                       description="Reproduce the paper: fig7_closed_loop.png, fig10_configurations.png, "
                                   "fig11_external.png, fig12_internal_paper_scale.png, "
                                   "fig12_internal_scale1.png, results.json and results.md in --out.")
    q.add_argument("--out", type=_out_dir, default="out/paper", help="output folder (default out/paper)")
    q.add_argument("--fast", action="store_true",
                   help="coarse precisions and short horizons (a quick look / the tests)")
    q.add_argument("--eps-external", type=_positive_float("--eps-external"), default=None,
                   help="SIVIA precision for Fig. 11 [m] (default 0.05; --fast 0.2)")
    q.add_argument("--eps-internal-paper", type=_positive_float("--eps-internal-paper"), default=None,
                   help="SIVIA precision for Fig. 12 at scale 0.1 [m] (default 0.02; --fast 0.05)")
    q.add_argument("--eps-internal-scale1", type=_positive_float("--eps-internal-scale1"), default=None,
                   help="SIVIA precision for Fig. 12 at scale 1 [m] (default 0.005; --fast 0.04)")
    q.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bars on the pavings (default: when stderr is a terminal)")
    q.set_defaults(func=cmd_paper)
    return ap


def main(argv=None) -> int:
    """Run the CLI; returns the exit code (see the module docstring). Never a traceback on stderr
    without -v: every failure is one line ``followset <command>: error: <message>``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    from .certificate import CertificateError
    from .validated import TubeBlowUp
    prog = f"followset {args.command}"

    def fail(message, code: int) -> int:
        print(f"{prog}: error: {_one_line(message)}", file=sys.stderr)
        return code

    try:
        # the budget is a context: follow_set, viable_set and the integrator honour it wherever they run
        with work_budget(max_boxes=getattr(args, "max_boxes", None), seconds=getattr(args, "time_limit", None)):
            return args.func(args)
    except KeyboardInterrupt:
        return fail("interrupted", EXIT_INTERRUPTED)
    except BudgetExceeded as exc:
        return fail(exc, EXIT_BUDGET)
    except CertificateError as exc:        # a ValueError carrying its own exit code (3, 4, 5)
        return fail(exc, exc.code)
    except (ValueError, OSError, TubeBlowUp) as exc:  # incl. MapSpecError, FormulaError, AtomicWriteError
        return fail(exc, 1)
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence: one line, not a traceback
        if args.verbose:
            log.exception("%s: unexpected error", prog)
        return fail(f"unexpected {type(exc).__name__}: {exc} (run with -v for the traceback)", 1)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
