"""The shield's field evaluation: the tape interpreter against its compiled straight-line form, one run.

    .venv/bin/python benchmarks/bench_tape.py              # every member field of paper, harbor, islands:3
    .venv/bin/python benchmarks/bench_tape.py --points 200000

For each backup field of the built-in maps' families (Ψ, JΨ, HΨ of the base field, what the shield's
rollouts evaluate once per control period), prints the tape length, ns per point with
:func:`followset.tape.eval_tape` (the interpreter) and with :func:`followset.tape.native_tape` (one
``cfunc`` per tape structure, called by address through :func:`followset.tape.call_native`), their ratio,
the compile time of the native form (0 when a field of the same structure compiled it already) and
whether both give the same bits on the points (they must: same operations, same order).
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from followset.fields import ConstantSpeed
from followset.mapspec import load_map
from followset.tape import call_native, eval_tape, native_address


@numba.njit(cache=True, nogil=True)
def _interpreted(code, consts, n_regs, outs, y, out):
    regs = np.zeros(n_regs)
    res = np.empty(outs.shape[0])
    for i in range(y.shape[0]):
        regs[0] = y[i, 0]
        regs[1] = y[i, 1]
        eval_tape(code, consts, regs, outs, res)
        out[i] = res


@numba.njit(cache=True, nogil=True)
def _native(address, consts, y, out):
    res = np.empty(out.shape[1])
    for i in range(y.shape[0]):
        call_native(address, y[i, 0], y[i, 1], consts, res)
        out[i] = res


def _best_ns(fn, args, n: int, repeats: int = 5) -> float:
    fn(*args)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn(*args)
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
            consts = np.ascontiguousarray(tape.consts, dtype=float)
            a, b = np.empty((len(y), len(tape.outs))), np.empty((len(y), len(tape.outs)))
            t = time.perf_counter()
            address = native_address(tape)
            compile_s = time.perf_counter() - t
            ti = _best_ns(_interpreted, (tape.code, consts, tape.n_regs, tape.outs, y, a), len(y))
            tn = _best_ns(_native, (address, consts, y, b), len(y))
            same = np.array_equal(a, b, equal_nan=True)
            print(f"{name:10s} {member:22s} {len(tape.code):5d} {ti:8.1f} {tn:10.1f} {ti / tn:6.1f} "
                  f"{compile_s:10.2f} {str(same):>10s}")


if __name__ == "__main__":
    main()
