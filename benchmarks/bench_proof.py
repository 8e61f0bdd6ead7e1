"""What the shield's proof (issue #12) costs in area, per map, measured in one run.

    .venv/bin/python benchmarks/bench_proof.py                     # paper, harbor, islands:3 (~5 min on 2 cores)
    .venv/bin/python benchmarks/bench_proof.py --map harbor

Side by side, with the same code and resolution (eps 0.1, cells 0.5 m):

* **before**: the follow set of the map's field under the map's constraints only, and its viable set
  (what format-1 certificates held);
* **after**: the certificate of format 2 (:func:`followset.certificate.certify`): the robust follow set
  (γ enclosed for every tracking error in E's box, the actuator envelope of the steady backup at the
  certified speed v) and its viable set, with the tail proof's outcome (``tail.proved``, and the ZOH bound
  against W_max when it does not close).

Prints INSIDE and V areas [m²], their ratio, the backup speed, the tail verdict and the times.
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
            "zoh_min": tail["zoh_min"], "W_max": tail["W_max"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default paper, harbor, islands:3)")
    ap.add_argument("--eps", type=float, default=0.1)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    print("| map | INSIDE before → after [m²] | V before → after [m²] | V after/before | backup v [m/s] | "
          "tail proved (min ZOH bound / W_max) | seconds before, after |")
    print("|---|---|---|---|---|---|---|")
    for name in args.map or ["paper", "harbor", "islands:3"]:
        r = measure(name, args.eps)
        zoh = "—" if r["zoh_min"] is None else f"{r['zoh_min']:.3g} / {r['W_max']:.3g}"
        print(f"| {r['map']} | {r['inside_before']:.0f} → {r['inside_after']:.0f} | {r['v_before']:.0f} → "
              f"{r['v_after']:.0f} | {r['v_after'] / max(r['v_before'], 1e-9):.3f} | {r['speed']:.2f} | "
              f"{'yes' if r['tail_proved'] else 'no'} ({zoh}) | {r['s_before']:.1f}, {r['s_after']:.1f} |",
              flush=True)


if __name__ == "__main__":
    main()
