"""Demo: PPO with and without the follow-set shield on the default map, compared in a report.

    python -m training.demo                 # full demo (training/configs/demo.yaml)
    python -m training.demo --quick         # smoke version of the whole pipeline
    python -m training.demo --steps 100000 --episodes 50 --jobs 1

1. the certificate of the default map (``paper``): follow set + viable set, built once
   (about 15 s) and cached (:func:`followset.certificate.cached_certificate`);
2. PPO (``training/configs/ppo.yaml``) trained shielded and unshielded with the same seed and
   budget, in two processes when ``jobs`` = 2 (one per core; each is single-threaded and
   seeded, so the result does not depend on ``jobs``);
3. both evaluated as trained (``training.evaluate``: deterministic policy, seeds disjoint
   from training);
4. ``OUT/report.md`` (default ``runs/demo/``): the table (success, return, violations during
   training and evaluation, interventions), the targets, ``learning_curves.png`` and
   ``followset.png`` (the certificate with the evaluation trajectories), plus ``summary.json``.

Measured here (2 cores, ``paper``, 600k steps per run, 2 jobs, 2026-12-24): 114 s wall time with the
certificates cached (the family's first certification adds 2-3 min). The shield is the default one: the
map's family, the members whose certificate proves the tail (``wide``, ``west-tight``; the Van der Pol
``main`` and the |e| ≤ 0.03 m/s loiter ``west`` are left out), so every step is verified. Seed 0 (the
default):

| | PPO + shield | PPO (no shield) |
|---|---|---|
| violations during training (steps) | 0 (3827 episodes) | 90 (3849 episodes) |
| interventions during training | 0.8% of steps | — |
| shielded steps not verified (training / evaluation) | 0 / 0 | — |
| evaluation success (100 episodes) | 100% | 100% |
| violations during evaluation | 0 | 0 |
| interventions during evaluation | 0.2% of steps | — |

Other seeds, same budget: seed 1 shielded 100% success (0 violations, 0 unverified steps; unshielded
54 violations in training), seed 2 100% (0, 0; unshielded 67). Before the shield kept only proved members
(Van der Pol ``main`` in use): seed 0 100%, seed 1 96%, seed 2 100%. At 300k steps seed 0 reached 100% but
seed 1 only 75% (``south-east`` 40%), hence the 600k default.

History: with the ``paper`` map's first third goal (16, −18), outside the certified viable set,
the shielded agents stopped at V's edge (58% success, 0% at that goal, unchanged from 150k to
500k steps and with other shield weights); at (0, −18), inside V but reached from the start
only against the Van der Pol circulation, training reached it (87%) but the deterministic
policy never did. The goal now sits at (24, −12), in V along the backup field's flow.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

from followset.atomic import atomic_write_text

from .common import read_yaml, setup_logging
from .config import CONFIG_DIR, ConfigError, apply_overrides, load_config, run_name, validate

__all__ = ["demo", "load_demo_config", "main"]

logger = logging.getLogger("training.demo")

DEMO_CONFIG = CONFIG_DIR / "demo.yaml"
_DEMO_KEYS = {"base_config", "map", "seed", "total_timesteps", "eval_episodes", "jobs", "overrides", "quick"}
SUCCESS_TARGET = 0.8


def load_demo_config(path: str | Path = DEMO_CONFIG, quick: bool = False) -> dict[str, Any]:
    """The demo settings of ``path`` (``quick``: with its ``quick`` section applied)."""
    path = Path(path)
    d = read_yaml(path)
    unknown = set(d) - _DEMO_KEYS
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {sorted(unknown)}; known: {sorted(_DEMO_KEYS)}")
    missing = _DEMO_KEYS - {"quick"} - set(d)
    if missing:
        raise ConfigError(f"{path}: missing key(s) {sorted(missing)}")
    q = d.pop("quick", None) or {}
    if quick:
        bad = set(q) - {"total_timesteps", "eval_episodes", "overrides"}
        if bad:
            raise ConfigError(f"{path}: quick: unknown key(s) {sorted(bad)}")
        d = {**d, **{k: v for k, v in q.items() if k != "overrides"},
             "overrides": {**(d["overrides"] or {}), **(q.get("overrides") or {})}}
    d["overrides"] = dict(d["overrides"] or {})
    base = Path(d["base_config"])
    d["base_config"] = str(base if base.is_absolute() else path.parent / base)
    return d


def run_configs(settings: dict[str, Any], overrides: Sequence[str] = ()) -> list[dict[str, Any]]:
    """The shielded and the unshielded PPO configs of the demo ``settings``."""
    cfg = load_config("ppo", settings["base_config"])
    cfg = apply_overrides(cfg, [f"{k}={json.dumps(v)}" for k, v in settings["overrides"].items()])
    cfg = apply_overrides(cfg, overrides)
    cfg.update(map=settings["map"], seed=settings["seed"], total_timesteps=settings["total_timesteps"],
               eval_episodes=settings["eval_episodes"])
    return [validate({**cfg, "shield": shield}, source="demo") for shield in (True, False)]


def _train_and_evaluate(cfg: dict[str, Any], run_dir: str, progress: bool, counter=None,
                        log_level: str = "INFO") -> None:
    from .callbacks import StepCounterCallback
    from .evaluate import evaluate
    from .train import train
    setup_logging(log_level)
    extra = [StepCounterCallback(counter)] if counter is not None else []
    train(cfg, run_dir=run_dir, progress=progress, callbacks=extra, command=["python", "-m", "training.demo"])
    evaluate(run_dir)


def _run_parallel(jobs: list[tuple[dict[str, Any], Path]], log_level: str, progress: bool) -> None:
    from tqdm.auto import tqdm
    ctx = mp.get_context("spawn")
    counters = [ctx.Value("q", 0) for _ in jobs]
    procs = [ctx.Process(target=_train_and_evaluate, args=(cfg, str(rd), False, c, log_level), name=rd.name)
             for (cfg, rd), c in zip(jobs, counters)]
    for p in procs:
        p.start()
    total = sum(cfg["total_timesteps"] for cfg, _ in jobs)
    with tqdm(total=total, unit="step", desc="training (both runs)", disable=not progress) as bar:
        while any(p.is_alive() for p in procs):
            bar.n = min(total, sum(c.value for c in counters))
            bar.refresh()
            time.sleep(1.0)
        bar.n = min(total, sum(c.value for c in counters))
        bar.refresh()
    for p in procs:
        p.join()
    failed = [(p.name, p.exitcode) for p in procs if p.exitcode != 0]
    if failed:
        raise RuntimeError(f"demo run(s) failed: {failed}; see their train.log in the run folders")


def demo(out: str | Path = "runs/demo", quick: bool = False, steps: int | None = None, episodes: int | None = None,
         seed: int | None = None, jobs: int | None = None, overrides: Sequence[str] = (),
         config: str | Path = DEMO_CONFIG, progress: bool = True, log_level: str = "INFO") -> Path:
    """Run the demo (see the module docstring) into ``out``; returns the path of ``report.md``."""
    import followset
    from followset.certificate import cached_certificate
    from followset.family import certify_family
    from followset.mapspec import load_map
    from trailer_env.config import ShieldConfig

    from . import report
    from .evaluate import evaluate
    from .train import train

    t_start = time.perf_counter()
    settings = load_demo_config(config, quick=quick)
    for key, value in (("total_timesteps", steps), ("eval_episodes", episodes), ("seed", seed), ("jobs", jobs)):
        if value is not None:
            settings[key] = value
    if isinstance(settings["jobs"], bool) or not isinstance(settings["jobs"], int) or settings["jobs"] < 1:
        raise ConfigError(f"parameter 'jobs' must be an integer >= 1, got {settings['jobs']!r}")
    cfgs = run_configs(settings, overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    map_spec = load_map(settings["map"])

    t = time.perf_counter()
    # validated here, before a family build of minutes
    shield_cfg = ShieldConfig(**(cfgs[0].get("shield_kwargs") or {}))
    family = None
    if map_spec.family and shield_cfg.family:
        # the shielded run uses the map's backup family: its members are certified here, on ``jobs`` processes
        # and into the cache, rather than one after the other inside the training process
        family = certify_family(map_spec, eps=shield_cfg.eps, cell_size=shield_cfg.cell_size,
                                workers=settings["jobs"], progress=progress, use_cache=True)
    cert = cached_certificate(map_spec, eps=shield_cfg.eps, cell_size=shield_cfg.cell_size)
    cert_s = time.perf_counter() - t
    logger.info("certificate of map %r ready in %.1f s: %s, V %.0f m²", map_spec.name, cert_s, cert.paving,
                cert.manifest["viable"]["area"])

    runs = [(cfg, out / run_name(cfg)) for cfg in cfgs]
    t = time.perf_counter()
    if settings["jobs"] >= 2:
        logger.info("training %s and %s in parallel (%d steps each)", runs[0][1].name, runs[1][1].name,
                    settings["total_timesteps"])
        _run_parallel(runs, log_level, progress)
    else:
        for cfg, rd in runs:
            train(cfg, run_dir=rd, progress=progress, command=["python", "-m", "training.demo"])
            evaluate(rd)
    train_eval_s = time.perf_counter() - t

    shielded = report.load_run(runs[0][1], "PPO + shield", color="black")
    plain = report.load_run(runs[1][1], "PPO (no shield)", color="C3")
    tr_s, tr_p = report.training_numbers(shielded), report.training_numbers(plain)
    ev_s, ev_p = shielded.evaluation["summary"], plain.evaluation["summary"]
    wall = time.perf_counter() - t_start
    budget = settings["total_timesteps"]
    targets = [
        ("PPO + shield: zero violations during training", tr_s["violation_steps"] == 0,
         f"{tr_s['violation_steps']} violation steps in {tr_s['episodes']} episodes"),
        ("PPO + shield: zero violations during evaluation", ev_s["violation_steps"] == 0,
         f"{ev_s['violation_steps']} violation steps in {ev_s['episodes']} episodes"),
        ("PPO + shield: every shielded step verified (the tail proved: ShieldConfig.proved_only)",
         tr_s["unverified"] == 0 and ev_s.get("unverified_steps", 0) == 0,
         f"{tr_s['unverified']} unverified steps during training, {ev_s.get('unverified_steps', 0)} during "
         f"evaluation"),
        (f"PPO + shield: evaluation success rate ≥ {SUCCESS_TARGET:.0%}", ev_s["success_rate"] >= SUCCESS_TARGET,
         f"{ev_s['success_rate']:.0%}"),
        ("PPO without shield, same budget: its violations", None,
         f"{tr_p['violation_steps']} during training ({tr_p['episodes']} episodes), "
         f"{ev_p['violation_steps']} during evaluation; success {ev_p['success_rate']:.0%}"),
    ]
    g = shielded.info.get("git", {})
    cmd = "python -m training.demo" + (" --quick" if quick else "") + (f" --steps {budget}" if steps else "")
    header = [f"# Shielded vs unshielded PPO on map `{map_spec.name}`{' (quick smoke run)' if quick else ''}", "",
              f"`{cmd}` — {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}, git "
              f"{str(g.get('revision', '?'))[:12]}{' (dirty)' if g.get('dirty') else ''}, followset "
              f"{followset.__version__}.", "",
              f"PPO (`{Path(settings['base_config']).name}`, {cfgs[0]['n_envs']} envs, VecNormalize), "
              f"{budget} timesteps per run, seed {settings['seed']}; evaluation: {settings['eval_episodes']} episodes "
              f"each, deterministic policy, seeds from 1000000 (disjoint from training), each run evaluated as "
              f"trained. Wall time {wall:.0f} s on this machine (certificate {cert_s:.1f} s, training + "
              f"evaluation {train_eval_s:.0f} s, {settings['jobs']} job(s)).", ""]
    if quick:
        header += ["*Quick mode: a tiny budget that checks the pipeline; the targets are not expected to hold.*", ""]
    footer = ["Violation = a step with `info[\"cost\"] > 0` (collision, hitch angle beyond the map's bound, "
              "or leaving the workspace); episodes end on a violation. Intervention = a step where the shield "
              "replaced the agent's action by the certified backup's."]
    path = report.write_report(out, [shielded, plain], cert=cert, map_spec=map_spec, header=header,
                               targets=targets, footer=footer, family=family)
    summary = {"map": map_spec.name, "total_timesteps": budget, "seed": settings["seed"], "quick": quick,
               "wall_s": round(wall, 1), "certificate_s": round(cert_s, 2), "train_eval_s": round(train_eval_s, 1),
               "shield": {"training": tr_s, "evaluation": ev_s, "train_s": shielded.info.get("train_s")},
               "noshield": {"training": tr_p, "evaluation": ev_p, "train_s": plain.info.get("train_s")},
               "targets": [{"target": c, "met": ok, "measured": m} for c, ok, m in targets]}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    for claim, ok, measured in targets:
        logger.info("%s %s: %s", "  " if ok is None else ("OK" if ok else "NO"), claim, measured)
    logger.info("demo finished in %.0f s; report: %s", wall, path.resolve())
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m training.demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    ap.add_argument("--quick", action="store_true", help="tiny budget: a smoke run of the whole pipeline")
    ap.add_argument("--steps", type=int, default=None, help="training timesteps per run (default: demo.yaml)")
    ap.add_argument("--episodes", type=int, default=None, help="evaluation episodes per run (default: demo.yaml)")
    ap.add_argument("--seed", type=int, default=None, help="seed of both runs (default: demo.yaml)")
    ap.add_argument("--jobs", type=int, default=None, help="parallel trainings, 1 or 2 (default: demo.yaml)")
    ap.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                    help="PPO config overrides for both runs (as in training.train)")
    ap.add_argument("--config", type=Path, default=DEMO_CONFIG, help="demo settings (default training/configs/demo.yaml)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bar")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        demo(args.out, quick=args.quick, steps=args.steps, episodes=args.episodes, seed=args.seed, jobs=args.jobs,
             overrides=args.overrides, config=args.config, progress=args.progress, log_level=args.log_level)
    except ConfigError as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
