"""Validated integration benchmark (issue #3), measured in one run.

Field VanDerPol(mu=1, scale=0.1); initial box of half-width 1e-6 around a point of
the limit cycle; one period (6.7 s). Prints the final tube width and seconds of
followset's interval Taylor / QR-Lohner integrator next to codac's ``CtcLohner``
at time steps 0.01 and 0.001.
Goal: at least as narrow as codac at 0.001, in less time than codac at 0.01.

Run: ``.venv/bin/python benchmarks/bench_validated.py [--skip-codac-fine]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from followset import VanDerPol
from followset.model import rk4_step
from followset.validated import TaylorIntegrator

T_END = 6.7
HALF_WIDTH = 1e-6


def cycle_point(field) -> np.ndarray:
    y = np.array([5.0, 0.0])
    for _ in range(20000):  # 100 s: transients gone
        y = rk4_step(field, y, 0.005)
    return y


def codac_lohner(y, dt: float):
    import codac as cd
    x = cd.VectorVar(2)
    s2 = 0.1 * 0.1  # the same float as VanDerPol(scale=0.1).scale**2
    F = cd.AnalyticFunction([x], cd.vec(x[1], -1.0 * (s2 * cd.sqr(x[0]) - 1) * x[1] - x[0]))
    td = cd.create_tdomain(cd.Interval(0, T_END), dt, True)
    tube = cd.SlicedTube(td, cd.IntervalVector(2))
    tube.set(cd.IntervalVector([[y[0] - HALF_WIDTH, y[0] + HALF_WIDTH],
                                [y[1] - HALF_WIDTH, y[1] + HALF_WIDTH]]), 0.0)
    ctc = cd.CtcLohner(F)
    t0 = time.perf_counter()
    ctc.contract(tube, cd.TimePropag.FWD)
    secs = time.perf_counter() - t0
    return tube(T_END).max_diam(), secs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--order", type=int, default=8)
    ap.add_argument("--dt", type=float, default=0.05)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-codac-fine", action="store_true", help="skip codac at dt=0.001 (~40 s)")
    args = ap.parse_args()
    field = VanDerPol(mu=1.0, scale=0.1)
    y = cycle_point(field)
    box = np.stack([y - HALF_WIDTH, y + HALF_WIDTH], axis=1)
    integ = TaylorIntegrator(field, order=args.order, dt=args.dt)
    integ.integrate(box, 0.1)  # compile the Taylor code once (not timed)
    best = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        tube = integ.integrate(box, T_END)
        secs = time.perf_counter() - t0
        best = secs if best is None else min(best, secs)
    ours_w = tube.final_width
    print(f"start {y}, half-width {HALF_WIDTH}, t_end {T_END} s")
    print(f"followset Taylor order {args.order}, dt {args.dt}: width {ours_w:.3e}  {best:.3f} s  "
          f"({len(tube.step_times) - 1} steps)")
    w01, s01 = codac_lohner(y, 0.01)
    print(f"codac CtcLohner dt 0.01 : width {w01:.3e}  {s01:.3f} s")
    if not args.skip_codac_fine:
        w001, s001 = codac_lohner(y, 0.001)
        print(f"codac CtcLohner dt 0.001: width {w001:.3e}  {s001:.3f} s")
        print(f"width ratio followset / codac(0.001) = {ours_w / w001:.3e}  (goal <= 1)")
    print(f"time ratio  followset / codac(0.01)  = {best / s01:.3f}  (goal < 1)")


if __name__ == "__main__":
    main()
