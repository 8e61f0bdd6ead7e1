"""What the shield's proof (issue #12) costs in area, per map, measured in one run.

    .venv/bin/python benchmarks/bench_proof.py                     # paper, harbor, islands:3 (~5 min on 2 cores)
    .venv/bin/python benchmarks/bench_proof.py --map harbor

Side by side, with the same code and resolution (eps 0.1, cells 0.5 m):

* **before**: the follow set of the map's field under the map's constraints only, and its viable set
  (what format-1 certificates held);
* **after**: the certificate of format 2 (:func:`followset.certificate.certify`): the robust follow set
  (γ enclosed for every tracking error in E's box, the actuator envelope of the steady backup at the
  certified speed v) and its viable set, with the tail proof's outcome (``tail.proved``, and the smallest
  held-input mismatch bound D̄ against D_max when it does not close).

Prints INSIDE and V areas [m²], their ratio, the backup speed, the tail verdict and the times; then, on the
cells of the limit cycle (the ones any proved tail must keep), the share that passes the ZOH proof by the
continuous-time bound of S5' (W_cell ≤ W_max), by the sampled-data bound of S6 (D̄ ≤ D_max) and, for a
rotation-equivariant field, by its radial form S6-R, same cells, same error radius, same run
(``followset.error_set``).
"""

from __future__ import annotations

import argparse
import logging
import time

from followset.certificate import certify
from followset.mapspec import load_map
from followset.sivia import follow_set
from followset.viability import viable_set


def measure(name: str, eps: float = 0.1, cell_size: float = 0.5) -> dict:
    spec = load_map(name)
    t = time.perf_counter()
    pav = follow_set(eps=eps, **spec.problem())
    V = viable_set(pav, cell_size=cell_size)
    before_s = time.perf_counter() - t
    t = time.perf_counter()
    cert = certify(spec, eps=eps, cell_size=cell_size)
    after_s = time.perf_counter() - t
    tail = cert.manifest["tail"]
    return {"map": name, "inside_before": pav.inside_area, "v_before": V.area, "s_before": before_s,
            "inside_after": cert.paving.inside_area, "v_after": float(cert.manifest["viable"]["area"]),
            "s_after": after_s, "speed": cert.backup_speed, "tail_proved": tail["proved"],
            "zoh_min": tail["zoh_min"], "D_max": tail["D_max"], "cert": cert, "spec": spec}


def zoh_routes(spec, cert, cell_size: float = 0.5) -> dict:
    """Share of the limit cycle's cells passing the ZOH proof by S5' and by S6 (same cells, same r, h)."""
    import numpy as np
    from followset import interval as ia
    from followset.certificate import TAIL_REFINE, TAIL_SPLITS, TAIL_Y_SPLITS, _cycle_cells, tail_problem
    from followset.error_set import cell_radii, radial_zoh_bound, sampled_zoh_bound, zoh_terms
    from followset.viability import split_cells
    tp = tail_problem(spec, cert.backup_speed)
    ses = tp["error_set"]
    cells = split_cells(cert.paving.inside, cell_size)
    cells = cells[_cycle_cells(spec.field, cells)]
    if len(cells) == 0:
        return {"cells": 0}
    y1 = ia.Interval(cells[:, 0, 0].copy(), cells[:, 0, 1].copy())
    y2 = ia.Interval(cells[:, 1, 0].copy(), cells[:, 1, 1].copy())
    W = zoh_terms(tp["field"], y1, y2, ses.region, tp["envelope"], float(ses.h), TAIL_SPLITS,
                  y_splits=TAIL_Y_SPLITS)["W"]
    D = sampled_zoh_bound(tp["field"], y1, y2, ses, tp["envelope"], TAIL_SPLITS, TAIL_Y_SPLITS, refine=TAIL_REFINE)
    center = tp["field"].rotation_center()
    s6r = None
    if center is not None:          # S6-R, from the cells' radii (rotation-equivariant fields)
        Dr = radial_zoh_bound(tp["field"], *cell_radii(center, y1, y2), ses, tp["envelope"], TAIL_SPLITS)
        s6r = float(np.mean(Dr <= ses.D_max))
    return {"cells": len(cells), "s5": float(np.mean(W <= ses.region.W_max)), "s6": float(np.mean(D <= ses.D_max)),
            "s6r": s6r, "W_max": ses.region.W_max, "D_max": ses.D_max, "r": float(ses.r)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default paper, harbor, islands:3)")
    ap.add_argument("--eps", type=float, default=0.1)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    print("| map | INSIDE before → after [m²] | V before → after [m²] | V after/before | backup v [m/s] | "
          "tail proved (min D̄ / D_max [m/s³]) | seconds before, after |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for name in args.map or ["paper", "harbor", "islands:3"]:
        r = measure(name, args.eps)
        rows.append(r)
        zoh = "—" if r["zoh_min"] is None else f"{r['zoh_min']:.3g} / {r['D_max']:.3g}"
        print(f"| {r['map']} | {r['inside_before']:.0f} → {r['inside_after']:.0f} | {r['v_before']:.0f} → "
              f"{r['v_after']:.0f} | {r['v_after'] / max(r['v_before'], 1e-9):.3f} | {r['speed']:.2f} | "
              f"{'yes' if r['tail_proved'] else 'no'} ({zoh}) | {r['s_before']:.1f}, {r['s_after']:.1f} |",
              flush=True)
    print()
    print("| map | error radius r [m/s] | limit-cycle cells | pass S5' (W ≤ W_max) | pass S6 (D̄ ≤ D_max) | "
          "pass S6-R (radial, D̄ ≤ D_max) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        z = zoh_routes(r["spec"], r["cert"])
        if z["cells"]:
            s6r = "— (no rotation centre)" if z["s6r"] is None else f"{100 * z['s6r']:.0f}%"
            print(f"| {r['map']} | {z['r']:.3g} | {z['cells']} | {100 * z['s5']:.0f}% (W_max {z['W_max']:.3g} m/s²) | "
                  f"{100 * z['s6']:.0f}% (D_max {z['D_max']:.3g} m/s³) | {s6r} |", flush=True)


if __name__ == "__main__":
    main()
