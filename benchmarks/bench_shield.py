"""Shielded against unshielded step throughput of TankTrailer-v0, measured in one run.

    .venv/bin/python benchmarks/bench_shield.py                       # every built-in map, ~3 min after certificates
    .venv/bin/python benchmarks/bench_shield.py --map paper --chunks 20
    .venv/bin/python benchmarks/bench_shield.py --map paper --ppo 8192  # also SB3 PPO training steps/s

Both envs come from ``gym.make`` (same wrappers) with ``terminate_on_violation=False``, so neither is
flattered by short episodes: episodes run to the 600-step limit. The shielded env is what users get
from ``shield=True``: the map's backup family, the members whose certificate proves the tail
(``ShieldConfig.proved_only``, the default; ``--single``: member 0's certificate alone, as before issue #13,
with ``proved_only=False`` since paper's and harbor's own backups do not prove their tails).

**Interleaved chunks.** This machine's speed drifts by ±30 % within minutes, so the two envs alternate
in chunks of ``--chunk`` steps, ``--chunks`` times, each continuing its own episodes: a slow phase of
the machine hits both. Printed per map and policy (random, adversarial): µs per step unshielded and
shielded, their ratio (total time; and the median and range over chunks), the intervention rate, the
time the shield spends deciding (µs per step, ``info["shield"]["decide_time"]``), the mean length of the
verified backup plan after a step (control periods, ``plan_steps``: about what the kernel simulates per
decision) and the hand-overs between members per 1000 steps.
Target of issue #12: ratio ≥ 0.4.

``--ppo N``: also trains stable-baselines3 PPO for N steps on paper, unshielded and shielded (same seed,
default hyper-parameters of ``training``), and prints the training steps/s ratio: what a user training a
shielded agent pays, the network updates included.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time

import gymnasium as gym

import trailer_env  # noqa: F401
from followset.certificate import cached_certificate
from followset.mapspec import load_map
from trailer_env.policies import AdversarialPolicy, RandomPolicy

TARGET = 0.4      # issue #12: shielded / unshielded steps per second


class _Runner:
    """One env and policy, stepped in chunks; keeps its own episode sequence and counters."""

    def __init__(self, env, policy):
        self.env, self.policy = env, policy
        env.reset(seed=0)
        policy.reset(0)
        for _ in range(100):                                  # warm-up (numba dispatch, caches)
            env.step(policy(env))
        env.reset(seed=1)
        policy.reset(1)
        self.episode, self.seconds, self.steps = 1, 0.0, 0
        self.interventions, self.decide, self.plan, self.switch_steps = 0, 0.0, 0, 0
        self._backup = None

    def chunk(self, n: int) -> float:
        env, policy = self.env, self.policy
        t = time.perf_counter()
        for _ in range(n):
            _, _, term, trunc, info = env.step(policy(env))
            sh = info.get("shield")
            if sh is not None:
                self.interventions += sh["intervened"]
                self.decide += sh["decide_time"]
                self.plan += sh["plan_steps"]
                self.switch_steps += self._backup is not None and sh["backup"] != self._backup
                self._backup = sh["backup"]
            if term or trunc:
                self.episode += 1
                env.reset(seed=self.episode)
                policy.reset(self.episode)
                self._backup = None
        dt = time.perf_counter() - t
        self.seconds += dt
        self.steps += n
        return dt


def _measure(name: str, policy_factory, chunks: int, chunk: int, single: bool) -> dict:
    kw = {"certificate": cached_certificate(load_map(name)), "shield": {"proved_only": False}} if single else \
        {"shield": True}
    plain = _Runner(gym.make("TankTrailer-v0", map=name, terminate_on_violation=False), policy_factory())
    shielded = _Runner(gym.make("TankTrailer-v0", map=name, terminate_on_violation=False, **kw), policy_factory())
    ratios = [plain.chunk(chunk) / shielded.chunk(chunk) for _ in range(chunks)]
    n = shielded.steps
    return {"plain_us": plain.seconds / plain.steps * 1e6, "shield_us": shielded.seconds / n * 1e6,
            "ratio": plain.seconds / shielded.seconds, "median": statistics.median(ratios),
            "lo": min(ratios), "hi": max(ratios), "interventions": shielded.interventions / n,
            "decide_us": shielded.decide / n * 1e6, "plan_steps": shielded.plan / n,
            "switches": shielded.switch_steps / n * 1000}


def _ppo(steps: int) -> tuple[float, float]:
    """Training steps/s of SB3 PPO on paper, unshielded and shielded (same seed and budget)."""
    from stable_baselines3 import PPO
    rates = []
    for shield in (False, True):
        env = gym.make("TankTrailer-v0", map="paper", shield=shield)
        model = PPO("MlpPolicy", env, seed=0, device="cpu", verbose=0)
        t = time.perf_counter()
        model.learn(steps)
        rates.append(steps / (time.perf_counter() - t))
    return rates[0], rates[1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default paper, harbor, islands)")
    ap.add_argument("--chunks", type=int, default=12, help="alternations of the two envs per configuration")
    ap.add_argument("--chunk", type=int, default=300, help="steps per chunk")
    ap.add_argument("--single", action="store_true", help="member 0's certificate alone, not the family")
    ap.add_argument("--ppo", type=int, default=0, metavar="N", help="also time N steps of PPO training on paper")
    args = ap.parse_args(argv)
    for k in ("chunks", "chunk"):
        if getattr(args, k) < 1:
            ap.error(f"--{k} must be >= 1, got {getattr(args, k)}")
    logging.basicConfig(level=logging.WARNING)
    rows = []
    for name in args.map or ["paper", "harbor", "islands"]:
        for pname, factory in (("random", lambda: RandomPolicy(0)),
                               ("adversarial", lambda name=name: AdversarialPolicy(name, seed=0))):
            rows.append((name, pname, _measure(name, factory, args.chunks, args.chunk, args.single)))
    what = "member 0 alone" if args.single else "the map family, its members that prove their tail (shield=True)"
    print(f"shield: {what}; "
          f"{args.chunks} alternating chunks of {args.chunk} steps")
    print(f"{'map':8s} {'policy':12s} {'plain us':>9s} {'shield us':>10s} {'ratio':>6s} {'median [range]':>19s} "
          f"{'interv.':>8s} {'decide us':>10s} {'plan':>8s} {'hand-overs/1k':>14s}")
    for name, pname, r in rows:
        print(f"{name:8s} {pname:12s} {r['plain_us']:9.1f} {r['shield_us']:10.1f} {r['ratio']:6.2f} "
              f"{r['median']:6.2f} [{r['lo']:.2f}, {r['hi']:.2f}] {r['interventions']:8.3f} {r['decide_us']:10.1f} "
              f"{r['plan_steps']:8.1f} {r['switches']:14.1f}{'' if r['ratio'] >= TARGET else '   below target'}")
    worst = min(r["ratio"] for _, _, r in rows)
    print(f"worst ratio shielded / unshielded = {worst:.2f} (target >= {TARGET})")
    if args.ppo:
        plain, shielded = _ppo(args.ppo)
        print(f"PPO training on paper, {args.ppo} steps: unshielded {plain:.0f} steps/s, shielded {shielded:.0f} "
              f"steps/s, ratio {shielded / plain:.2f}")


if __name__ == "__main__":
    main()
