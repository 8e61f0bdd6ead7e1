"""Evaluate a trained run: deterministic policy on fixed seeds, safety and shield statistics.

    python -m training.evaluate runs/ppo-paper-shield-s0 --episodes 100 [--shield/--no-shield] [--video]

Episode k is reset with seed ``EVAL_SEED_BASE + k`` (1 000 000 + k), disjoint from the
training seeds (seed .. seed + n_envs - 1, checked). The shield setting defaults to the
run's (``config.yaml``); the env is the run's (map, action mode, env kwargs, episode limit
unless ``--max-episode-steps``), its observations normalized with the run's saved
``VecNormalize`` statistics. The run folder is untrusted input: the model and the statistics are
read by :mod:`training.runfolder` (nothing is unpickled). Written into the run folder (atomically),
``<tag>`` = ``shield`` or ``noshield``:

* ``eval_<tag>.json`` — per-episode values and the summary: return, episodic cost, length,
  interventions (mean / std), success rate, violation rate (episodes with a step of cost > 0),
  violation steps, shield intervention rate (intervened steps / steps), shielded steps not verified
  (``info["shield"]["verified"]`` False: 0 with the default shield), and per goal;
* ``eval_<tag>.md`` — the summary as a markdown table (also logged);
* ``eval_<tag>_trajectories.npz`` — the trailer centre y of every step (``points`` (N, 2),
  episode k is ``points[offsets[k]:offsets[k + 1]]``; read with :func:`load_trajectories`);
* ``videos/<tag>/`` with ``--video`` — the first ``--video-episodes`` episodes (gymnasium ``RecordVideo``).

``--maps M1 M2 ...`` evaluates on other maps than the run's (held-out maps of the islands generalization
task: episode k on map (1 000 000 + k) mod K, :class:`training.multimap.MultiMapEnv`), ``--name NAME``
writes ``eval_<tag>_<NAME>.*`` instead (so a held-out evaluation does not replace the run's own). Besides
``return`` (the reward the agent was trained on, shield and follow-set terms included), every episode has
``task_return``: the sum of the env's own terms (progress, success, collision, effort), comparable between
algorithms whatever terms they add.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from followset.atomic import atomic_write, atomic_write_text
from trailer_env.rewards import REWARD_TERMS

from .common import EVAL_SEED_BASE, make_config_env, setup_logging
from .runfolder import VECNORM_FILE, load_model, load_run_config, load_vecnormalize

#: the env's own reward terms (``info["rewards"]``), summed into ``task_return``
TASK_TERMS = REWARD_TERMS

__all__ = ["TASK_TERMS", "evaluate", "load_run_config", "load_trajectories", "markdown_table", "eval_tag", "main"]

logger = logging.getLogger("training.evaluate")


def eval_tag(shield: bool) -> str:
    """``"shield"`` or ``"noshield"``: the suffix of an evaluation's files."""
    return "shield" if shield else "noshield"


def load_trajectories(path: str | Path) -> list[np.ndarray]:
    """The per-episode trailer paths (each (T + 1, 2)) of an ``eval_<tag>_trajectories.npz``."""
    with np.load(path, allow_pickle=False) as d:
        pts, off = d["points"], d["offsets"]
    return [pts[off[k]:off[k + 1]] for k in range(len(off) - 1)]


def _mean_std(x) -> dict[str, float]:
    x = np.asarray(x, dtype=float)
    return {"mean": float(x.mean()), "std": float(x.std())} if x.size else {"mean": float("nan"), "std": float("nan")}


def summarize(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Summary statistics of per-episode records (see the module docstring)."""
    steps = sum(e["length"] for e in episodes)
    interventions = sum(e["interventions"] for e in episodes)
    unverified = sum(e.get("unverified", 0) for e in episodes)
    return {
        "episodes": len(episodes),
        "return": _mean_std([e["return"] for e in episodes]),
        "task_return": _mean_std([e.get("task_return", e["return"]) for e in episodes]),
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "cost": _mean_std([e["cost"] for e in episodes]),
        "violation_rate": float(np.mean([e["violations"] > 0 for e in episodes])),
        "violation_steps": int(sum(e["violations"] for e in episodes)),
        "intervention_rate": float(interventions / steps) if steps else 0.0,
        "interventions": _mean_std([e["interventions"] for e in episodes]),
        "interventions_total": int(interventions),
        "unverified_steps": int(unverified),
        "length": _mean_std([e["length"] for e in episodes]),
        "steps": int(steps),
        "by_goal": {str(g): {"episodes": len(es), "success_rate": float(np.mean([e["success"] for e in es])),
                             "violation_rate": float(np.mean([e["violations"] > 0 for e in es])),
                             "intervention_rate": float(sum(e["interventions"] for e in es)
                                                        / max(1, sum(e["length"] for e in es)))}
                    for g, es in _by_goal(episodes).items()},
        "by_map": {str(m): {"episodes": len(es), "success_rate": float(np.mean([e["success"] for e in es])),
                            "violation_rate": float(np.mean([e["violations"] > 0 for e in es]))}
                   for m, es in _group(episodes, "map").items()},
    }


def _by_goal(episodes: list[dict[str, Any]]) -> dict[Any, list[dict[str, Any]]]:
    return _group(episodes, "goal")


def _group(episodes: list[dict[str, Any]], key: str) -> dict[Any, list[dict[str, Any]]]:
    groups: dict[Any, list[dict[str, Any]]] = {}
    for e in episodes:
        groups.setdefault(e.get(key), []).append(e)
    return dict(sorted(groups.items(), key=lambda kv: str(kv[0])))


def markdown_table(summary: dict[str, Any], title: str = "") -> str:
    """The summary as a two-column markdown table."""
    s = summary
    rows = [("episodes", f"{s['episodes']}"),
            ("success rate", f"{s['success_rate']:.3f}"),
            ("return (mean ± std)", f"{s['return']['mean']:.2f} ± {s['return']['std']:.2f}"),
            ("task return, env terms only (mean ± std)",
             f"{s['task_return']['mean']:.2f} ± {s['task_return']['std']:.2f}" if "task_return" in s else "—"),
            ("episodic cost (mean ± std)", f"{s['cost']['mean']:.3f} ± {s['cost']['std']:.3f}"),
            ("violation rate (episodes)", f"{s['violation_rate']:.3f}"),
            ("violation steps", f"{s['violation_steps']}"),
            ("shield intervention rate (steps)", f"{s['intervention_rate']:.4f}"),
            ("interventions per episode (mean ± std)",
             f"{s['interventions']['mean']:.2f} ± {s['interventions']['std']:.2f}"),
            ("shielded steps not verified", f"{s.get('unverified_steps', 0)}"),
            ("episode length (mean ± std)", f"{s['length']['mean']:.1f} ± {s['length']['std']:.1f}")]
    lines = ([f"### {title}", ""] if title else []) + ["| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows]
    if len(s.get("by_goal", {})) > 1:
        lines += [f"| success rate, goal {g} ({b['episodes']} episodes) | {b['success_rate']:.3f} |"
                  for g, b in s["by_goal"].items()]
    if len(s.get("by_map", {})) > 1:
        lines += [f"| success rate, map {m} ({b['episodes']} episodes) | {b['success_rate']:.3f} |"
                  for m, b in s["by_map"].items()]
    return "\n".join(lines) + "\n"


def evaluate(run_dir: str | Path, episodes: int | None = None, shield: bool | None = None, video: bool = False,
             video_episodes: int = 3, max_episode_steps: int | None = None,
             deterministic: bool = True, maps: Sequence[str] | None = None,
             name: str | None = None) -> dict[str, Any]:
    """Evaluate the run in ``run_dir`` and write its ``eval_<tag>.*`` files (see the module docstring).

    :param run_dir: a finished training run folder.
    :param episodes: number of episodes (default: the run's ``eval_episodes``).
    :param shield: evaluate inside the shield (default: as trained).
    :param video: record the first ``video_episodes`` episodes into ``run_dir/videos/<tag>/``.
    :param max_episode_steps: episode limit (default: the run's).
    :param deterministic: use the policy's mode instead of sampling.
    :param maps: evaluate on these maps (one per episode, from the seed) instead of the run's.
    :param name: suffix of the files (``eval_<tag>_<name>.*``); letters, digits, ``-`` and ``_``.
    :returns: ``{"run_dir", "shield", "seeds", "summary", "episodes": [...]}``.
    """
    from stable_baselines3.common.vec_env import DummyVecEnv

    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    episodes = cfg["eval_episodes"] if episodes is None else episodes
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"parameter 'episodes' must be an integer >= 1, got {episodes!r}")
    if isinstance(video_episodes, bool) or not isinstance(video_episodes, (int, np.integer)) or video_episodes < 0:
        raise ValueError(f"parameter 'video_episodes' must be an integer >= 0, got {video_episodes!r}")
    shield = cfg["shield"] if shield is None else bool(shield)
    max_steps = cfg["max_episode_steps"] if max_episode_steps is None else max_episode_steps
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"parameter 'max_episode_steps' must be an integer >= 1, got {max_steps!r}")
    seeds = [EVAL_SEED_BASE + k for k in range(int(episodes))]
    train_seeds = set(range(cfg["seed"], cfg["seed"] + cfg["n_envs"]))
    if train_seeds & set(seeds):      # impossible for a validated config; kept as the guard of the claim
        raise ValueError(f"evaluation seeds overlap the training seeds {sorted(train_seeds)}")
    tag = eval_tag(shield)
    if name is not None:
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", name):
            raise ValueError(f"parameter 'name' must be 1-64 letters, digits, '-' or '_', got {name!r}")
        tag = f"{tag}_{name}"
    if maps is not None:
        maps = list(maps)
        if not maps or not all(isinstance(m, str) and m for m in maps):
            raise ValueError(f"parameter 'maps' must be a non-empty list of map names, got {maps!r}")

    def factory(render_mode=None):
        return make_config_env(cfg, render_mode, shield=shield, max_episode_steps=max_steps, maps=maps)

    venv = DummyVecEnv([factory])
    try:
        norm = load_vecnormalize(run_dir / VECNORM_FILE, venv, training=False)
        model = load_model(run_dir, env=norm, cfg=cfg, device="cpu")
    except BaseException:
        venv.close()
        raise
    norm.norm_reward = False
    env = factory("rgb_array" if video else None)
    if video and video_episodes:
        from gymnasium.wrappers import RecordVideo
        vdir = run_dir / "videos" / tag
        env = RecordVideo(env, video_folder=str(vdir), episode_trigger=lambda k: k < video_episodes,
                          name_prefix=f"eval-{tag}", disable_logger=True)
        logger.info("recording the first %d episode(s) into %s", video_episodes, vdir)
    logger.info("evaluating %s: %d episodes, shield %s (trained %s), seeds %d..%d", run_dir, episodes, shield,
                cfg["shield"], seeds[0], seeds[-1])
    records: list[dict[str, Any]] = []
    points: list[np.ndarray] = []
    t0 = time.perf_counter()
    shield_seen = False
    try:
        for k, seed in enumerate(seeds):
            obs, info = env.reset(seed=seed)
            goal = info.get("goal_name")
            map_name = info.get("map_name", (maps or [cfg["map"]])[0])
            path = [env.unwrapped.trailer_position.copy()]
            ret = cost = task_ret = 0.0
            length = viol = interv = unver = 0
            done = False
            while not done:
                action, _ = model.predict(norm.normalize_obs(obs[None]), deterministic=deterministic)
                obs, r, terminated, truncated, info = env.step(action[0])
                ret += float(r)
                task_ret += sum(float(v) for k, v in (info.get("rewards") or {}).items() if k in TASK_TERMS)
                c = float(info.get("cost", 0.0))
                cost += c
                viol += c > 0
                sh = info.get("shield")
                if sh is not None:
                    shield_seen = True
                    interv += bool(sh.get("intervened", False))
                    unver += not sh.get("verified", False)
                length += 1
                path.append(env.unwrapped.trailer_position.copy())
                done = terminated or truncated
            records.append({"seed": seed, "return": ret, "task_return": task_ret, "map": map_name,
                            "success": bool(info.get("is_success", False)),
                            "cost": cost, "violations": int(viol), "interventions": int(interv),
                            "unverified": int(unver),
                            "length": length, "truncated": bool(truncated),
                            "goal": goal})
            points.append(np.asarray(path, dtype=float))
    finally:
        env.close()
        norm.close()
    if shield and not shield_seen:
        logger.warning("evaluated with shield=True, but no step info had a 'shield' entry")
    summary = summarize(records)
    result = {"run_dir": str(run_dir), "algo": cfg["algo"], "map": cfg["map"], "maps": maps or [cfg["map"]],
              "name": name, "shield": shield,
              "trained_with_shield": cfg["shield"], "deterministic": deterministic, "max_episode_steps": max_steps,
              "seeds": [seeds[0], seeds[-1]], "seconds": round(time.perf_counter() - t0, 2),
              "summary": summary, "episodes": records}
    atomic_write_text(run_dir / f"eval_{tag}.json", json.dumps(result, indent=1))
    title = f"{run_dir.name}: evaluation, shield {'on' if shield else 'off'}"
    table = markdown_table(summary, title)
    atomic_write_text(run_dir / f"eval_{tag}.md", table)
    offsets = np.cumsum([0] + [len(p) for p in points])
    arrays = dict(points=np.concatenate(points), offsets=offsets, success=np.array([r["success"] for r in records]),
                  violation=np.array([r["violations"] > 0 for r in records]))
    atomic_write(run_dir / f"eval_{tag}_trajectories.npz", lambda fh: np.savez_compressed(fh, **arrays))
    logger.info("evaluation (%.1f s) -> %s\n%s", result["seconds"], run_dir / f"eval_{tag}.json", table)
    return result


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path, help="a training run folder (python -m training.train)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's eval_episodes, 100)")
    ap.add_argument("--shield", action=argparse.BooleanOptionalAction, default=None,
                    help="evaluate inside the follow-set shield (default: as the run was trained)")
    ap.add_argument("--video", action="store_true", help="record videos (gymnasium RecordVideo, rgb_array)")
    ap.add_argument("--video-episodes", type=int, default=3, help="episodes recorded with --video (default 3)")
    ap.add_argument("--max-episode-steps", type=int, default=None, help="episode limit (default: the run's)")
    ap.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy's mode")
    ap.add_argument("--maps", nargs="+", default=None, metavar="MAP",
                    help="evaluate on these maps instead of the run's (e.g. held-out islands:8 islands:9)")
    ap.add_argument("--name", default=None, help="file suffix: eval_<tag>_<NAME>.* (default: none)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        evaluate(args.run_dir, episodes=args.episodes, shield=args.shield, video=args.video,
                 video_episodes=args.video_episodes, max_episode_steps=args.max_episode_steps,
                 deterministic=not args.stochastic, maps=args.maps, name=args.name)
    except ValueError as exc:
        ap.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
