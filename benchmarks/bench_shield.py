"""Shielded against unshielded step throughput of TankTrailer-v0, measured in one run.

    .venv/bin/python benchmarks/bench_shield.py                 # every built-in map, ~2 min after certificates
    .venv/bin/python benchmarks/bench_shield.py --map paper --steps 20000

Both envs come from ``gym.make`` (same wrappers) with ``terminate_on_violation=False``,
so neither is flattered by short episodes: episodes run to the 600-step limit.
Per map and policy (random, adversarial) it prints steps/s unshielded and
shielded, their ratio (target: >= 0.25), the intervention rate and the mean
time the shield spends deciding (one compiled call: the proposed step plus the
backup rollout) and the mean length of the verified backup plans.
"""

from __future__ import annotations

import argparse
import logging
import time

import gymnasium as gym

import trailer_env  # noqa: F401
from followset.certificate import cached_certificate
from followset.mapspec import load_map
from trailer_env.policies import AdversarialPolicy, RandomPolicy


def _run(env, policy, steps: int) -> dict:
    env.reset(seed=0)
    policy.reset(0)
    for _ in range(50):                                   # warm-up (numba dispatch, caches)
        env.step(policy(env))
    env.reset(seed=1)
    policy.reset(1)
    iv, decide, plan, ep = 0, 0.0, 0, 1
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, info = env.step(policy(env))
        sh = info.get("shield")
        if sh is not None:
            iv += sh["intervened"]
            decide += sh["decide_time"]
            plan += sh["plan_steps"]
        if term or trunc:
            ep += 1
            env.reset(seed=ep)
            policy.reset(ep)
    dt = time.perf_counter() - t
    return {"steps_per_s": steps / dt, "interventions": iv / steps, "decide_us": decide / steps * 1e6,
            "plan_steps": plan / steps}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default paper, harbor, islands)")
    ap.add_argument("--steps", type=int, default=12000, help="timed steps per configuration")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    rows = []
    for name in args.map or ["paper", "harbor", "islands"]:
        cert = cached_certificate(load_map(name))
        for pname, make_policy in (("random", lambda: RandomPolicy(0)),
                                   ("adversarial", lambda: AdversarialPolicy(name, seed=0))):
            plain = _run(gym.make("TankTrailer-v0", map=name, terminate_on_violation=False), make_policy(),
                         args.steps)
            shielded = _run(gym.make("TankTrailer-v0", map=name, terminate_on_violation=False, shield=True,
                                     certificate=cert), make_policy(), args.steps)
            rows.append((name, pname, plain, shielded))
    print(f"{'map':8s} {'policy':12s} {'plain st/s':>11s} {'shield st/s':>12s} {'ratio':>6s} "
          f"{'interv.':>8s} {'decide us':>10s} {'plan steps':>10s}")
    for name, pname, p, s in rows:
        ratio = s["steps_per_s"] / p["steps_per_s"]
        print(f"{name:8s} {pname:12s} {p['steps_per_s']:11.0f} {s['steps_per_s']:12.0f} {ratio:6.2f} "
              f"{s['interventions']:8.3f} {s['decide_us']:10.1f} {s['plan_steps']:10.1f}"
              f"{'' if ratio >= 0.25 else '   below the 0.25 target'}")
    worst = min(s["steps_per_s"] / p["steps_per_s"] for _, _, p, s in rows)
    print(f"worst ratio shielded / unshielded = {worst:.2f} (target >= 0.25)")


if __name__ == "__main__":
    main()
