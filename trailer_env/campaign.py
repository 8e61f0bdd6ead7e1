"""Safety campaigns: many episodes of a reference policy, shielded or not, with violations counted.

    python -m trailer_env.campaign --map paper --random 1000 --adversarial 200

Counts are taken from the env's own ``info["cost"]`` (pymunk geometry), not
from the shield's model: a violation is a step with cost > 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time

import gymnasium as gym

from followset.atomic import atomic_write_text

from .policies import AdversarialPolicy, RandomPolicy

__all__ = ["CampaignResult", "run_campaign", "main"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class CampaignResult:
    map: str
    policy: str
    shield: bool
    episodes: int
    steps: int
    violation_steps: int           # steps with info["cost"] > 0
    violating_episodes: int
    successes: int
    interventions: int
    seconds: float
    unverified_steps: int = 0      # shielded steps with info["shield"]["verified"] False (0 by default config)

    @property
    def violation_rate(self) -> float:
        """Fraction of episodes with at least one violation."""
        return self.violating_episodes / max(self.episodes, 1)

    @property
    def intervention_rate(self) -> float:
        return self.interventions / max(self.steps, 1)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(violation_rate=self.violation_rate, intervention_rate=self.intervention_rate)
        return d


def run_campaign(map: str, policy: str, episodes: int, shield: bool | dict, seed: int = 0, progress: bool = False,
                 env_kwargs: dict | None = None) -> CampaignResult:
    """``episodes`` episodes of ``policy`` ('random' or 'adversarial') on ``map``; episode k uses seed + k.
    ``shield``: False, True, or ShieldConfig fields (e.g. ``{"family": False}``: member 0 alone)."""
    if policy not in ("random", "adversarial"):
        raise ValueError(f"run_campaign: parameter 'policy' must be 'random' or 'adversarial', got {policy!r}")
    env = gym.make("TankTrailer-v0", map=map, shield=shield, **(env_kwargs or {}))
    pol = RandomPolicy(seed) if policy == "random" else AdversarialPolicy(map, seed=seed)
    steps = vsteps = vep = succ = iv = unverified = 0
    t0 = time.perf_counter()
    it = range(episodes)
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc=f"{map} {policy} {'shielded' if shield else 'unshielded'}", leave=False)
    for k in it:
        env.reset(seed=seed + k)
        pol.reset(seed + k)
        done, violated = False, False
        while not done:
            _, _, term, trunc, info = env.step(pol(env))
            steps += 1
            if info["cost"] > 0:
                vsteps += 1
                violated = True
            if shield:
                iv += bool(info["shield"]["intervened"])
                unverified += not info["shield"]["verified"]
            done = term or trunc
        vep += violated
        succ += bool(info["is_success"])
    env.close()
    res = CampaignResult(map, policy, bool(shield), episodes, steps, vsteps, vep, succ, iv, time.perf_counter() - t0,
                         unverified)
    logger.info("campaign %s", res.to_dict())
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trailer_env.campaign", description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default: every built-in map)")
    ap.add_argument("--random", type=int, default=1000, help="episodes of the random policy")
    ap.add_argument("--adversarial", type=int, default=200, help="episodes of the adversarial policy")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    maps = args.map or ["paper", "harbor", "islands"]
    rows = []
    for m in maps:
        for pol, n in (("random", args.random), ("adversarial", args.adversarial)):
            for shield in (False, True):
                rows.append(run_campaign(m, pol, n, shield, seed=args.seed, progress=True).to_dict())
    lines = ["| map | policy | shield | episodes | violating episodes | violation rate | interventions / step "
             "| unverified steps | successes | steps/s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['map']} | {r['policy']} | {'on' if r['shield'] else 'off'} | {r['episodes']} | "
                     f"{r['violating_episodes']} | {r['violation_rate']:.3f} | {r['intervention_rate']:.3f} | "
                     f"{r['unverified_steps'] if r['shield'] else '—'} | {r['successes']} | "
                     f"{r['steps'] / r['seconds']:.0f} |")
    logger.info("results\n%s", "\n".join(lines))
    if args.json:
        atomic_write_text(args.json, json.dumps(rows, indent=2))
    print("\n".join(lines))   # noqa: T201 - the CLI's output
    shielded_bad = sum(r["violation_steps"] for r in rows if r["shield"])
    return 0 if shielded_bad == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
