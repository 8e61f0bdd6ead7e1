"""Follow-set benchmarks (issue #2), measured in one run on this machine.

1. Internal case (Van der Pol mu=1, scale=1, box [-4, 4]², ℓ = 1, hitch 70°, eps = 0.005)
   against codac 2's ``sivia`` on the same inequality ℓ²·det(Ψ, L²Ψ)² − tan²(70°)·|Ψ|⁶ ≤ 0
   and the same eps: time ratio (goal ≤ 1) and INSIDE area vs codac's inner area (goal ≥).
2. External case (the ``paper`` map, eps = 0.05): seconds (goal < 2 s; the paper: 90 s).

Run: ``.venv/bin/python benchmarks/bench_followset.py [--repeat 3]``
"""

from __future__ import annotations

import argparse
import json
import math
import time

from followset import follow_set, internal_problem, paper_problem


def best_of(fn, repeat):
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def codac_internal(eps: float, ell: float = 1.0, deg: float = 70.0):
    import codac as cd
    y = cd.VectorVar(2)
    P = y[1]
    Q = -(cd.sqr(y[0]) - 1) * y[1] - y[0]
    # L²Ψ = JΨ·Ψ with JΨ = [[0, 1], [-2 y1 y2 - 1, -(y1² - 1)]]
    L2p = Q
    L2q = (-2 * y[0] * y[1] - 1) * P + (-(cd.sqr(y[0]) - 1)) * Q
    det = P * L2q - Q * L2p
    n2 = cd.sqr(P) + cd.sqr(Q)
    t2 = math.tan(math.radians(deg)) ** 2
    f = cd.AnalyticFunction([y], ell**2 * cd.sqr(det) - t2 * n2 * n2 * n2)
    X = cd.IntervalVector([[-4, 4], [-4, 4]])
    t0 = time.perf_counter()
    paving = cd.sivia(X, f, cd.Interval(-cd.oo, 0), eps)
    seconds = time.perf_counter() - t0  # sivia only: extracting boxes below is not charged
    inner = paving.boxes(cd.PavingInOut.inner)
    bound = paving.boxes(cd.PavingInOut.bound)
    area = lambda bs: sum(b[0].diam() * b[1].diam() for b in bs)  # noqa: E731
    return {"seconds": seconds, "inner_area": area(inner), "boundary_area": area(bound),
            "inner_boxes": len(inner), "boundary_boxes": len(bound)}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs (default 3)")
    ap.add_argument("--json", help="also write the numbers to this file")
    args = ap.parse_args()

    eps = 0.005
    follow_set(eps=0.5, **internal_problem())  # compile the field's expressions once (not timed)
    t_ours, ours = best_of(lambda: follow_set(eps=eps, **internal_problem()), args.repeat)
    codac_runs = [codac_internal(eps) for _ in range(args.repeat)]
    codac = min(codac_runs, key=lambda r: r["seconds"])
    t_codac = codac["seconds"]
    print(f"internal case, eps={eps}:")
    print(f"  followset: {t_ours:8.3f} s  INSIDE area {ours.inside_area:.6f}  UNDECIDED area "
          f"{ours.undecided_area:.6f}  boxes {len(ours.inside)}/{len(ours.undecided)}/{len(ours.outside)}")
    print(f"  codac    : {t_codac:8.3f} s  inner  area {codac['inner_area']:.6f}  boundary  area "
          f"{codac['boundary_area']:.6f}")
    print(f"  time ratio followset/codac = {t_ours / t_codac:.3f}   (goal <= 1)")
    print(f"  INSIDE area - codac inner  = {ours.inside_area - codac['inner_area']:+.6f} m²  (goal >= 0)")

    eps_ext = 0.05
    follow_set(eps=1.0, **paper_problem())
    t_ext, ext = best_of(lambda: follow_set(eps=eps_ext, **paper_problem()), args.repeat)
    print(f"external case (paper map), eps={eps_ext}: {t_ext:.3f} s (goal < 2 s, paper: 90 s)  {ext}")
    result = {"internal": {"eps": eps, "followset_s": t_ours, "codac_s": t_codac,
                           "time_ratio": t_ours / t_codac, "followset_inside_area": ours.inside_area,
                           "codac_inner_area": codac["inner_area"],
                           "followset_undecided_area": ours.undecided_area,
                           "codac_boundary_area": codac["boundary_area"]},
              "external": {"eps": eps_ext, "seconds": t_ext, **ext.summary()}}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()
