"""Backup families (issue #13): coverage, certify time, and what the shield costs a safe agent, in one run.

    .venv/bin/python benchmarks/bench_family.py                          # paper, harbor, islands:3
    .venv/bin/python benchmarks/bench_family.py --map islands:0 --map islands:1 --episodes 30 --jobs 2
    .venv/bin/python benchmarks/bench_family.py --no-cold --episodes 0 --map paper --map harbor --islands 0-9

Per map it prints, side by side for the map's own backup alone ("one field") and its whole family:

* coverage: the area of the union of the members' viable sets over the free area, and the share of every
  goal disc inside it (sampled on a 0.25 m grid: a figure, not a proof); also the union over the members whose
  tail is proved (``tail proved``: where the shield's guarantee holds for all time, ``info["shield"]["verified"]``);
* certify time of the family on ``--jobs`` processes (cold: a fresh cache folder) and with the family cached,
  and each certified member's own certify time (its manifest's ``seconds``), their sum and the best wall time
  that much work allows on ``--jobs`` processes (the rest is the schedule and the workers' start);
* the scripted goal seeker (trailer_env.policies.GoalSeekerPolicy, flat mode), ``--episodes`` episodes:
  success, violations, mean episode length, unshielded, shielded by member 0 alone and by the whole family (both
  with ``proved_only=False``) and by the default shield (the members that prove their tail), the
  intervention rate, hand-overs and the shield's mean decide time per step (and per step where the plan in
  use verified: the common case, one check whatever the family's size).

It ends with one coverage table of every map run (``--episodes 0`` skips the goal seeker: coverage only).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import tempfile
import time


import trailer_env  # noqa: F401
from followset.family import candidate_loiters, certify_family, family_coverage
from followset.mapspec import load_map
from trailer_env.env import TankTrailerEnv
from trailer_env.policies import GoalSeekerPolicy
from trailer_env.shield import FollowSetShield


def _episodes(env, n: int, shielded: bool) -> dict:
    pol = GoalSeekerPolicy()
    succ = viol = steps = iv = 0
    decide = decide_ok = 0.0
    n_ok = 0
    for ep in range(n):
        env.reset(seed=1000 + ep)
        pol.reset(ep)
        bad = False
        for _ in range(600):
            _, _, term, trunc, info = env.step(pol(env))
            steps += 1
            bad |= info["cost"] > 0
            if shielded:
                sh = info["shield"]
                iv += sh["intervened"]
                decide += sh["decide_time"]
                if not sh["intervened"]:
                    decide_ok += sh["decide_time"]
                    n_ok += 1
            if term or trunc:
                break
        succ += bool(info["is_success"])
        viol += bad
    out = {"success": succ / n, "violations": viol, "length": steps / n}
    if shielded:
        out.update(interventions=iv / steps, decide_us=decide / steps * 1e6,
                   decide_ok_us=decide_ok / max(n_ok, 1) * 1e6, switches=env.switches)
    return out


def _padded(spec, n: int):
    """``spec`` with its family padded to ``n`` members (the map's own field counts as one): first the clockwise
    twins of its loiter members (both directions, as issue #13 asks), then the candidates of
    :func:`followset.family.candidate_loiters`, free-space loiters before goal loiters; a field already in the
    family is skipped."""
    from followset.fields import Loiter
    from followset.mapspec import BackupMember
    family = list(spec.family)
    if n <= len(spec.members()):
        return spec
    twins = [BackupMember(f"{m.name}-cw", dataclasses.replace(m.field, clockwise=True), m.backup)
             for m in family if isinstance(m.field, Loiter) and not m.field.clockwise]
    cands = candidate_loiters(spec)
    free = [c for c in cands if c.name.startswith("free")]
    order = twins + free + [c for c in cands if not c.name.startswith("free")]
    seen = {spec.field} | {m.field for m in family}
    for c in order:
        if len(family) + 1 >= n:
            break
        if c.field not in seen:
            seen.add(c.field)
            family.append(c)
    return dataclasses.replace(spec, family=tuple(family))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--map", action="append", help="map (repeatable; default paper, harbor, islands:3)")
    ap.add_argument("--episodes", type=int, default=30, help="goal-seeker episodes per configuration")
    ap.add_argument("--jobs", type=int, default=2, help="processes certifying the family members")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold certify timing (uses the cache only)")
    ap.add_argument("--islands", metavar="A-B", help="also the generated maps islands:A .. islands:B")
    ap.add_argument("--members", type=int, metavar="N",
                    help="pad every map's family to N members (clockwise twins of its loiters, then candidates of "
                         "followset.family.candidate_loiters): the certify-time figure of issue #13 is for >= 8 "
                         "members on paper, whose own family has 3")
    args = ap.parse_args(argv)
    if args.members is not None and args.members < 1:
        ap.error(f"--members must be >= 1, got {args.members}")
    if args.episodes < 0:
        ap.error(f"--episodes must be >= 0, got {args.episodes}")
    maps = list(args.map or ([] if args.islands else ["paper", "harbor", "islands:3"]))
    if args.islands:
        try:
            a, b = (int(v) for v in args.islands.split("-"))
        except ValueError:
            ap.error(f"--islands must be A-B (two integers), got {args.islands!r}")
        maps += [f"islands:{k}" for k in range(a, b + 1)]
    logging.basicConfig(level=logging.WARNING)
    summary = []
    for name in maps:
        spec = load_map(name)
        if args.members is not None:
            spec = _padded(spec, args.members)
        cold = float("nan")
        per_member = ""
        if not args.no_cold:
            with tempfile.TemporaryDirectory() as tmp:
                t = time.perf_counter()
                cold_fam = certify_family(spec, workers=args.jobs, cache_dir=tmp, use_cache=True, progress=False)
                cold = time.perf_counter() - t
            # each certified member's own certify time (its manifest); where the cold wall time goes
            secs = [(m.name, float(m.certificate.manifest["seconds"])) for m in cold_fam.certified]
            if secs:
                work = sum(s for _, s in secs)
                per_member = ("  cold certify per certified member: " + ", ".join(f"{n} {s:.1f}" for n, s in secs)
                              + f" s; {work:.1f} s of work, at best {max(work / args.jobs, max(s for _, s in secs)):.1f}"
                              f" s on {args.jobs} processes")
        t = time.perf_counter()
        certify_family(spec, workers=args.jobs, use_cache=True, progress=False)    # the default cache
        t_fill = time.perf_counter() - t
        t = time.perf_counter()
        fam = certify_family(spec, workers=args.jobs, use_cache=True, progress=False)
        cached = time.perf_counter() - t
        one = family_coverage([fam.members[0].certificate.viable_cells] if fam.members[0].certified else [], spec)
        allc = family_coverage([m.certificate.viable_cells for m in fam.certified], spec)
        proved = [m for m in fam.certified if m.certificate.manifest["tail"]["proved"]]
        ver = family_coverage([m.certificate.viable_cells for m in proved], spec)
        print(f"\n{name}: {len(fam.members)} members, {len(fam.certified)} certified "
              f"({', '.join(m.name for m in fam.members if not m.certified) or 'none'} refused); tail proved: "
              f"{', '.join(m.name for m in proved) or 'none'}")
        print(f"  certify on {args.jobs} processes: cold {cold:.1f} s, first use of the default cache {t_fill:.1f} s, "
              f"cached {cached:.2f} s")
        if per_member:
            print(per_member)
        print(f"  {'':14s} {'one field':>10s} {'family':>10s} {'tail proved':>12s}")
        print(f"  {'coverage':14s} {one['coverage']:10.1%} {allc['coverage']:10.1%} {ver['coverage']:12.1%}   "
              f"(free area {allc['free_area']:.0f} m²)")
        for g in allc["goals"]:
            print(f"  {'goal ' + g:14s} {one['goals'][g]:10.1%} {allc['goals'][g]:10.1%} {ver['goals'][g]:12.1%}")
        summary.append((name, len(fam.certified), len(fam.members), allc["free_area"], one, allc, ver, cold))
        if not args.episodes:
            continue
        rows = {"unshielded": _episodes(TankTrailerEnv(map=spec), args.episodes, False)}
        # member 0 alone and the whole family take unproved tails too (proved_only=False, the explicit opt-in);
        # the default shield keeps the members that prove theirs
        unproved = {"proved_only": False}
        solo = FollowSetShield(TankTrailerEnv(map=spec), certificate=fam.members[0].certificate, config=unproved)
        rows["shield, one field"] = _episodes(solo, args.episodes, True)
        famsh = FollowSetShield(TankTrailerEnv(map=spec), certificate=fam, config=unproved)
        rows[f"shield, family ({len(famsh.members)})"] = _episodes(famsh, args.episodes, True)
        if any(m.verified for m in famsh.members):
            proved_sh = FollowSetShield(TankTrailerEnv(map=spec), certificate=fam)
            rows[f"shield, proved ({len(proved_sh.members)}; default)"] = _episodes(proved_sh, args.episodes, True)
        print(f"  goal seeker, {args.episodes} episodes:")
        print(f"  {'':24s} {'success':>8s} {'viol.':>6s} {'length':>7s} {'interv.':>8s} {'switch':>7s} "
              f"{'decide µs':>10s} {'(accepted)':>10s}")
        for k, r in rows.items():
            extra = (f"{r['interventions']:8.1%} {r['switches']:7d} {r['decide_us']:10.0f} {r['decide_ok_us']:10.0f}"
                     if "interventions" in r else "")
            print(f"  {k:24s} {r['success']:8.0%} {r['violations']:6d} {r['length']:7.0f} {extra}")
    print("\ncoverage of the union of V: share of the free area, and of the least covered goal disc; tail proved: "
          "the area share of the union over the members whose tail is proved")
    print(f"  {'map':12s} {'members':>8s} {'free m²':>8s} {'area, one field':>16s} {'family':>8s} "
          f"{'goal, one field':>16s} {'family':>8s} {'tail proved':>12s} {'cold certify s':>15s}")
    def least(c):
        return f"{min(c['goals'].values()):.1%}" if c["goals"] else "-"
    for name, n_ok, n, free, one, allc, ver, cold in summary:
        print(f"  {name:12s} {f'{n_ok}/{n}':>8s} {free:8.0f} {one['coverage']:16.1%} {allc['coverage']:8.1%} "
              f"{least(one):>16s} {least(allc):>8s} {ver['coverage']:12.1%} {cold:15.1f}")


if __name__ == "__main__":
    main()
