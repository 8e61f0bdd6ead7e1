"""The shield's field evaluation: the tape interpreter against its compiled straight-line form, one run.

    .venv/bin/python benchmarks/bench_tape.py              # every member field of paper, harbor, islands:3
    .venv/bin/python benchmarks/bench_tape.py --points 200000

For each backup field of the built-in maps' families (Ψ, JΨ, HΨ of the base field, what the shield's
rollouts evaluate once per control period), prints the tape length, ns per point with
:func:`followset.tape.eval_tape` (the interpreter, through ``Tape.__call__``) and with
:func:`followset.tape.native_tape` (one ``cfunc`` per tape structure, called by address through
:func:`followset.tape.call_native`, via :func:`followset.tape.eval_native`), their ratio,
the compile time of the native form (0 when a field of the same structure compiled it already) and
whether both give the same bits on the points (they must: same operations, same order).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from followset.fields import ConstantSpeed
from followset.mapspec import load_map
from followset.tape import eval_native, native_address


def _best_ns(fn, n: int, repeats: int = 5) -> float:
    fn()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best / n * 1e9


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default paper, harbor, islands:3)")
    ap.add_argument("--points", type=int, default=100000, help="points per timing")
    args = ap.parse_args(argv)
    if args.points < 1:
        ap.error(f"--points must be >= 1, got {args.points}")
    print(f"{'map':10s} {'member':22s} {'ops':>5s} {'tape ns':>8s} {'native ns':>10s} {'ratio':>6s} "
          f"{'compile s':>10s} {'same bits':>10s}")
    for name in args.map or ["paper", "harbor", "islands:3"]:
        spec = load_map(name)
        lo, hi = np.asarray(spec.workspace, dtype=float)[:, 0], np.asarray(spec.workspace, dtype=float)[:, 1]
        y = np.random.default_rng(0).uniform(lo, hi, (args.points, 2))
        for member, mspec in spec.members():
            field = mspec.field.base if isinstance(mspec.field, ConstantSpeed) else mspec.field
            tape = field.tape(("psi", "jacobian", "hessian"))
            t = time.perf_counter()
            native_address(tape)                      # compiles it, unless a field of this structure did
            compile_s = time.perf_counter() - t
            ti = _best_ns(lambda: tape(y), len(y))   # Tape.__call__: eval_tape per point
            tn = _best_ns(lambda: eval_native(tape, y), len(y))
            a, b = tape(y), eval_native(tape, y)
            same = np.array_equal(a, b, equal_nan=True)
            print(f"{name:10s} {member:22s} {len(tape.code):5d} {ti:8.1f} {tn:10.1f} {ti / tn:6.1f} "
                  f"{compile_s:10.2f} {str(same):>10s}")


if __name__ == "__main__":
    main()
