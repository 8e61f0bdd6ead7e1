"""The follow-set shield: model-predictive shielding of TankTrailer-v0 with a per-map certificate.

```python
env = gym.make("TankTrailer-v0", map="paper", shield=True)            # certificate from the cache
env = FollowSetShield(TankTrailerEnv(map="harbor"), certificate="harbor.cert")
```

## How it decides

The backup policy is the paper's: the tracking controller β (ë + k1·ė + k0·e = 0)
making the trailer centre y follow the map's field Ψ, whose follow set and
viable subset V the certificate proves (:mod:`followset.certificate`). For each
proposed action the shield

1. simulates the step with the env's own integrator (the same compiled RK4 of
   :func:`followset.model.advance_row`, the same flat input as the env);
2. rolls the backup out from the resulting state, again with the env's
   integrator, for at most ``horizon`` seconds;
3. accepts the action only if no RK4 substep of the step and of the rollout
   violates a constraint (true robot geometry against the obstacles with
   ``collision_margin``, the workspace with ``workspace_margin``, the hitch bound
   minus ``hitch_margin``) and the rollout reaches a state with small tracking
   error (|e| ≤ ``tracking_tolerance``, |ė| ≤ ``tracking_rate_tolerance``) and y
   deep enough inside V: ``viable_margin`` + ``viable_margin_gain`` × (2|e| + |ė|·1 s)
   (at the paper's gains the error decays as e(t) = (e0 + (ė0 + e0)t)e^(−t), so the
   trailer's remaining drift from the field, ∫|e| dt, is at most 2|e0| + |ė0|).

Otherwise it applies the backup's action at the current state — the next action
of the last verified plan, which starts where the robot is (β is a feedback and
the model deterministic, so following it reproduces the plan). Reset redraws
the start (from the env's own generator) until the backup is verified from it.
All of this is one compiled call per step (:mod:`trailer_env.shield_kernels`).

## The guarantee and its assumptions

No step of a shielded episode violates a constraint (the env's ``info["cost"]``
is 0), whatever the agent does, provided

* the certificate's claims hold: the shield uses a certificate only after it was verified
  from scratch against the env's map (:func:`followset.certificate.verify_certificate`), on
  this machine, now or earlier as a local HMAC trust record proves
  (:func:`followset.trust.trusted_certificate`; a file's own hashes prove nothing);
* the simulated model is the true model (the env is: the shield uses its integrator
  and its geometry, checked against pymunk by the tests);
* violations are judged at the RK4 substeps, as the env judges them;
* after the verified horizon, the robot on the backup with residual tracking
  error below the tolerances stays in the follow set: V is invariant for the
  exact Ψ-flow (proved by the certificate) and the end point's clearance inside V
  is at least the residual drift bound times ``viable_margin_gain`` (plus
  ``viable_margin``). V is invariant in the certificate's sense: from a V cell the
  flow stays in the INSIDE paving and is back in V after every period/6 (22 s on
  ``paper``), so between visits y may be outside V but never outside INSIDE.

What it does not cover: a different model (real robot, other substeps than the
certificate's env), the backup inputs exceeding the agent's envelope (the
backup's flat input is applied unclipped, as the proof assumes).

## What it adds to ``info`` and the reward

``info["shield"]``: ``intervened`` (bool), ``agent_action`` (the proposed flat
input a, (2,)), ``applied_action`` (the flat input applied), ``reason`` ("" when
accepted, else what failed and where, e.g. ``"backup_rollout: collision at
t=+3.2 s"``), ``time`` (seconds spent deciding), ``plan_steps`` (control periods
of the verified backup plan from the new state).

Reward terms (:class:`~trailer_env.config.ShieldConfig` weights), added to the
reward and to ``info["rewards"]``: ``intervention`` = −intervention_penalty on a
step the shield overrides; ``follow_set`` = −follow_set_penalty on a step that
ends with y outside the INSIDE paving (raster lookup: pixels fully covered by
INSIDE boxes; conservative on the boundary).

## Rendering

The INSIDE paving (green) and V (blue) are drawn under the robot, interventions
are marked with red crosses at the trailer centre and a red frame border.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from followset.certificate import Certificate, CertificateError
from followset.raster import depth_raster   # re-exported: the raster of V and INSIDE the shield reads
from followset.trust import trusted_certificate

from . import dynamics, kernels
from . import shield_kernels as sk
from .config import ShieldConfig, coerce
from .env import TankTrailerEnv, check_action
from .geometry import MapGeometry

__all__ = ["FollowSetShield", "ShieldConfig", "SHIELD_REWARD_TERMS", "depth_raster", "make_env"]

logger = logging.getLogger(__name__)

#: the reward terms the shield adds to ``info["rewards"]`` (weights in :class:`ShieldConfig`)
SHIELD_REWARD_TERMS = ("intervention", "follow_set")


class FollowSetShield(gym.Wrapper):
    __doc__ = __doc__

    def __init__(self, env: gym.Env, certificate: Certificate | str | Path | None = None,
                 config: ShieldConfig | dict | None = None, cache_dir: str | Path | None = None):
        """
        Parameters
        ----------
        env : gym.Env
            A ``TankTrailerEnv`` (or a wrapper of one; the shield should sit *inside*
            ``TimeLimit``, as ``gym.make(..., shield=True)`` puts it).
        certificate : Certificate, path or None
            The map's certificate; None takes it from the cache (built with a progress
            bar when missing). Whatever the source, it is used only once verified
            (:func:`followset.trust.trusted_certificate`): from scratch on first use,
            afterwards by a local trust record (HMAC under a per-user key in the cache
            folder); a certificate object is checked as it is now and copied. It must
            be for the env's map; else, or if it fails, CertificateError (code 3 other
            map, 4 altered or malformed, 5 a claim does not hold).
        config : ShieldConfig or dict
            Rollout horizon, tolerances, margins and reward weights.
        cache_dir : path
            Certificate cache and trust store (default ``$FOLLOWSET_CACHE`` or
            ``~/.cache/followset``).
        """
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, TankTrailerEnv):
            raise ValueError(f"FollowSetShield: parameter 'env' must be a TankTrailerEnv (or wrap one), "
                             f"got {type(base).__name__}")
        self.config = cfg = coerce(ShieldConfig, config, "config")
        spec = base.map_spec
        if isinstance(certificate, Certificate) and certificate.manifest.get("map_sha256") != spec.content_hash():
            raise CertificateError(
                f"FollowSetShield: the certificate is for map {certificate.manifest.get('map_name')!r} "
                f"(hash {str(certificate.manifest.get('map_sha256'))[:12]}), not for the env's map {spec.name!r} "
                f"(hash {spec.content_hash()[:12]})", 3)
        if certificate is not None and not isinstance(certificate, (Certificate, str, Path)):
            raise ValueError(f"FollowSetShield: parameter 'certificate' must be a Certificate, a path or None, "
                             f"got {type(certificate).__name__}")
        # the one way to a certificate: verified from scratch on first use, then by its local trust record
        # (a file's own hashes prove nothing); an object is copied, so later changes to it cannot reach us
        cert = trusted_certificate(certificate, spec, cache_dir=cache_dir, eps=cfg.eps, cell_size=cfg.cell_size)
        if len(cert.viable_cells) == 0:
            raise CertificateError(f"FollowSetShield: the certificate of map {spec.name!r} has an empty viable "
                                   f"set: no backup is verified anywhere", 5)
        self.certificate = cert
        self.field = cert.paving.field
        self._base = base
        self._params = base.step_params                     # the env's own integrator and flat input
        self._geom = kernels.robot_geometry(MapGeometry(spec), collision_margin=cfg.collision_margin,
                                            workspace_margin=cfg.workspace_margin)
        self._tape = sk.field_tape(self.field.tape(("psi", "jacobian", "hessian")))
        root = np.asarray(cert.paving.box, dtype=float)
        lim = base.limits
        self._vok, v_x0, v_y0, v_gx, v_gy = depth_raster(cert.viable_cells, root)
        self._inside_ok, *self._inside_grid = depth_raster(cert.paving.inside, root)
        dt = base.sim.control_period
        self._max_steps = int(math.ceil(cfg.horizon / dt))
        self._min_steps = int(math.ceil(cfg.min_horizon / dt - 1e-9))
        self._sp = sk.shield_params(
            k1=lim.tracking_k1, k0=lim.tracking_k0, min_z3=1e-6, hitch_limit=base.hitch_bound - cfg.hitch_margin,
            e_tol=cfg.tracking_tolerance, ed_tol=cfg.tracking_rate_tolerance, v_x0=v_x0, v_y0=v_y0, v_gx=v_gx,
            v_gy=v_gy, margin_base=cfg.viable_margin, margin_gain=cfg.viable_margin_gain,
            pole=math.sqrt(lim.tracking_k0), collision_margin=cfg.collision_margin, max_steps=self._max_steps,
            min_steps=self._min_steps)
        self._out = np.empty(6)
        self._zero2 = np.zeros(2)
        self._plan_left = 0
        self._n_steps = 0
        self._n_interventions = 0
        self._overlays_added = False
        self.field_speed_check = self._field_speed_report()

    # ------------------------------------------------------------ helpers
    def _field_speed_report(self) -> dict:
        """Largest |Ψ| on V's cell centres against the env's speed band (the backup is applied unclipped)."""
        c = self.certificate.viable_cells.mean(axis=2)
        v = float(np.max(np.linalg.norm(self.field(c), axis=1))) if len(c) else 0.0
        lim = self._base.limits
        rep = {"max_field_speed_on_V": v, "env_max_speed": lim.max_speed}
        if v > lim.max_speed:
            logger.info("shield: the backup field reaches %.2f m/s on V, above the agent's speed cap %.2f m/s; "
                        "the backup input is applied unclipped (the guarantee holds for the model)", v, lim.max_speed)
        return rep

    def _rollout(self, s: np.ndarray) -> tuple[int, int]:
        q = np.array(s, dtype=float)
        return sk.backup_rollout(q, self._params, self._sp, self._tape, self._vok, self._geom)

    def verify_backup(self, s) -> tuple[str, int]:
        """(status, periods) of the backup rollout from state s (6,): status 'verified' or what failed."""
        s = np.asarray(s, dtype=float)
        if s.shape != (6,):
            raise ValueError(f"verify_backup: parameter 's' must be a (6,) state (x, v1), got shape {s.shape}")
        st, k = self._rollout(s)
        return sk.STATUS[st], int(k)

    def backup_trajectory(self, s, seconds: float) -> np.ndarray:
        """States (n + 1, 6) of the backup from s every control period for ``seconds`` (no checks)."""
        n = int(math.ceil(seconds / self._base.sim.control_period))
        out = np.empty((n + 1, 6))
        sk.rollout_states(np.asarray(s, dtype=float), self._params, self._sp, n, self._tape, out)
        return out

    def in_follow_set(self, y) -> bool:
        """y (2,) in a raster pixel covered by the INSIDE paving (the ``follow_set`` reward term's test)."""
        return sk.depth_at(float(y[0]), float(y[1]), self._inside_ok, *self._inside_grid) >= 0

    @property
    def intervention_rate(self) -> float:
        """Interventions per step since the wrapper was made."""
        return self._n_interventions / max(self._n_steps, 1)

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        b = self._base
        for tries in range(1, self.config.max_start_tries + 1):
            s = b.full_state
            st, k = self._rollout(s)
            if st == sk.OK:
                break
            if options and "state" in options:
                raise ValueError(f"reset: option 'state' = {s.tolist()} is not a safe start for the shield: "
                                 f"the backup from it fails ({sk.STATUS[st]} after {k * b.sim.control_period:.1f} s)")
            logger.debug("shield reset: start %s rejected (%s); redrawing", s[:5], sk.STATUS[st])
            obs, info = self.env.reset(options=options)       # the env's generator continues: deterministic
        else:
            raise RuntimeError(f"FollowSetShield: no start of map {b.map_spec.name!r} verified safe for the "
                               f"backup in {self.config.max_start_tries} draws (last: {sk.STATUS[st]})")
        self._plan_left = int(k)
        b.render_alert = False
        if b.render_mode is not None and not self._overlays_added:
            b.add_render_overlay(self.certificate.paving.inside, (60, 180, 75, 60))
            b.add_render_overlay(self.certificate.viable_cells, (31, 79, 255, 60))
            self._overlays_added = True
        info = dict(info)
        info["shield"] = {"start_draws": tries, "plan_steps": int(k)}
        return obs, info

    def step(self, action):
        t0 = time.perf_counter()
        b = self._base
        if not b.has_state:
            raise gym.error.ResetNeeded("call reset() before step()")
        s = b.full_state
        act = check_action(action, (2,))                    # ValueError on NaN/inf or a wrong shape
        flat_mode = b.flat_mode
        if flat_mode:
            a_in = self._zero2
        else:
            a_in = dynamics.flat_input(s[None], act[None], b.action_mode, b.limits, b.hitch,
                                       z=b.flat_state[None])[0]
        out = self._out
        st, phase, k = sk.shield_check(s, act, a_in, flat_mode, self._params, self._sp, self._tape, self._vok,
                                       self._geom, out)
        intervened = st != sk.OK
        agent_a = out[0:2].copy()
        if intervened:
            applied = out[2:4].copy()
            reason = f"{sk.PHASES[phase]}: {sk.STATUS[st]}"
            if phase == 1:
                reason += f" at t=+{(k + 1) * b.sim.control_period:.1f} s"
            b.set_flat_override(applied)                    # the backup's flat input, applied on env.step
            y = b.flat_state                                # z1, z2 = the trailer centre y
            b.render_marks.append((float(y[0]), float(y[1])))
            self._plan_left -= 1
        else:
            applied, reason = agent_a, ""
            self._plan_left = int(k)
        b.render_alert = intervened
        decide_s = time.perf_counter() - t0
        obs, reward, terminated, truncated, info = self.env.step(action)
        left = self._plan_left
        if intervened and not terminated and (left == self._min_steps - 1 or (left < 0 and left % 10 == 0)):
            # Past its end the plan needs no extension: its end point was deep enough in V with small
            # tracking error, which V's invariance covers. Re-verifying (now and then, not every step)
            # restores a model-checked look-ahead; it may fail while y is between two visits of V.
            s2 = b.full_state
            st2, k2 = self._rollout(s2)
            if st2 == sk.OK:
                self._plan_left = int(k2)
            else:
                logger.debug("shield: following the backup past its verified plan (in V's certificate); "
                             "re-verification from %s: %s", s2[:5], sk.STATUS[st2])
        cfg = self.config
        terms = {"intervention": -cfg.intervention_penalty if intervened else 0.0,
                 "follow_set": 0.0 if self.in_follow_set(b.flat_state) else -cfg.follow_set_penalty}
        info["rewards"] = {**info["rewards"], **terms}
        reward = float(reward) + terms["intervention"] + terms["follow_set"]
        self._n_steps += 1
        self._n_interventions += int(intervened)
        info["shield"] = {"intervened": intervened, "agent_action": agent_a, "applied_action": applied,
                          "reason": reason, "time": time.perf_counter() - t0, "decide_time": decide_s,
                          "plan_steps": max(self._plan_left, 0)}
        return obs, reward, terminated, truncated, info


def make_env(shield: bool | dict | ShieldConfig = False, certificate: Certificate | str | Path | None = None,
             shield_cache: str | Path | None = None, **kwargs) -> gym.Env:
    """Entry point of ``TankTrailer-v0``: the env, wrapped by :class:`FollowSetShield` if ``shield``.

    ``shield``: False (plain env), True (default :class:`ShieldConfig`), or a ShieldConfig / dict.
    ``certificate``: the map's certificate or its path (default: from the cache ``shield_cache``).
    """
    env = TankTrailerEnv(**kwargs)
    if shield is False or shield is None:
        if certificate is not None:
            raise ValueError("make_env: parameter 'certificate' given but shield=False; pass shield=True")
        return env
    if shield is True:
        config = None
    elif isinstance(shield, (dict, ShieldConfig)):
        config = shield
    else:
        raise ValueError(f"parameter 'shield' must be a bool, a ShieldConfig or a dict, got {shield!r}")
    return FollowSetShield(env, certificate=certificate, config=config, cache_dir=shield_cache)
