r"""The follow-set shield: model-predictive shielding of TankTrailer-v0 with a per-map certificate.

```python
env = gym.make("TankTrailer-v0", map="paper", shield=True)            # certificate from the cache
env = FollowSetShield(TankTrailerEnv(map="harbor"), certificate="harbor.cert")
```

## How it decides

The backup policy is the paper's tracking controller β (ë + k1·ė + k0·e = 0) making the trailer
centre y follow the certificate's backup field Ψ (:func:`proof_terms`), its input applied exactly as
an agent's would be: a = envelope_row(z, clip(β1, ±max_jerk), clip(β2, ±max_turn_accel)). Its gains
depend on the tracking error ξ = (e, ė) alone: the certified (k1, k0) (``ActionLimits.tracking_k1/k0``,
what the certificate proves) where ξᵀ(P⊗I₂)ξ ≤ APPROACH_SWITCH·c, a 1 % larger set than the error set E,
and the *approach gains* ``ShieldConfig.approach_k1/k0`` (default 5, 6.25: a double pole at −2.5 instead
of −1) outside it. Outside E nothing is proved about β: every step there is simulated and checked, so
any gains are sound, and faster ones reach E sooner (the random agent's plans: 67 → 41 control periods
on paper, ``benchmarks/bench_shield.py``). For each proposed action the shield

1. simulates the step with the env's own integrator (the compiled RK4 of
   :func:`followset.model.advance_row`, the same flat input as the env);
2. rolls the backup out from the resulting state, again with the env's integrator, for at most
   ``horizon`` seconds;
3. accepts the action only if every RK4 substep of the step and of the rollout keeps, at both of its
   ends, a clearance from the obstacles and the workspace walls and a hitch-angle margin at least the
   substep's continuous-time motion bound (:func:`trailer_env.motion.substep_motion_row`, floored by
   the ``ShieldConfig`` margins), and the rollout ends (after ``min_horizon``) with the tracking error
   ξ = (e, ė) in the certificate's error set E and y in V.

Otherwise it applies the backup's input at the current state: the next input of the last verified plan
(β is a feedback and the model deterministic, so following it reproduces the plan). Reset redraws the
start (from the env's own generator) until the backup is verified from it. All of this is one compiled
call per step (:mod:`trailer_env.shield_kernels`).

## The theorem (design ``docs/design/shield_proof.md`` §1)

**Theorem.** Let a ``TankTrailerEnv`` run map M with ``ActionLimits`` 𝓛 and ``SimConfig`` (h, n), and
let this shield hold a certificate C verified for (M, 𝓛, v, k1, k0, h). Then for every sequence of
agent actions, in every shielded episode:

1. every applied flat input a_k lies in the agent's set A(z_k) = {envelope_row(z_k, (c0·J, c1·T)) :
   c ∈ [−1, 1]²}, so ``info["shield"]["applied_action"]`` is an action of the agent's box
   (``applied_normalized`` is the c that asks for it);
2. the continuous-time solution of eq. (2) + (4) with a_k held on [kh, (k+1)h] satisfies every
   constraint of M (no overlap with the obstacles, inside the workspace, |x3 − x4| ≤ hitch bound) for
   all t ≥ 0,

under the assumptions below. No tunable factor carries the proof: the former ``tracking_tolerance``,
``tracking_rate_tolerance``, ``viable_margin`` and ``viable_margin_gain`` are removed, and the margins
of ``ShieldConfig`` are floors of the computed ones.

| # | assumption | how it is enforced or tested |
|---|---|---|
| A1 | C's claims hold | ``trusted_certificate``: verified from scratch on first use, then by an HMAC trust record the file does not control |
| A2 | the model is eq. (2)+(4) integrated by the env's RK4; per substep (dt ≤ ``RK_DT_MAX`` = 0.1 s), the RK4 state differs from the continuous solution from the same state by ≤ ``RK_EPS`` (1 mm) in every robot point and ``RK_EPS_ANGLE`` (2 mrad) in the hitch angle | refused config: the shield uses the env's own (h, n) and refuses dt > ``RK_DT_MAX``; the bounds are added to every margin; tests: 20 000 random states against 64-substep re-integration (safety factor ≥ 16), and every shielded step re-integrated with 64 substeps |
| A3 | C was made for 𝓛, v, k1, k0, h | refused config: ``sim.control_period`` must equal the certificate's, every envelope field of ``ActionLimits`` the certificate's (the message names the field and both values) |
| A4 | actuator feasibility in the tail: β(Z(y, ξ)) ∈ int A(Z(y, ξ)) for y ∈ R, ξ ∈ E, so the applied input is β itself | interval proof in C: ``ActuatorEnvelope`` (steady backup, every INSIDE box) and ``followset.error_set.actuator_feasible`` per R cell (only when ``tail.proved``) |
| A5 | the sampled loop keeps ξ ∈ E = {ξᵀ(P⊗I₂)ξ ≤ c} at every sampling instant and in the region E(c_i) ⊃ E in between, while y ∈ R | interval proof in C (``followset.error_set`` S6: exact rational contraction of the held-input error map, and the held-input mismatch D̄ ≤ D_max per R cell); closes only where the backup's curvature varies slowly (``tail.proved`` says, per certificate); tested: ``tests/test_sampled_error_set.py``, ``tests/test_tail_invariance.py`` (300 s backup rollouts from the boundary of E stay in E) |
| A6 | robust follow set: y ∈ R, ξ ∈ E ⇒ x = Φ(y, Ψ + e, JΨ(Ψ + e) + ė) meets every constraint | interval proof in C (SIVIA with e, ė as interval inputs) |
| A7 | robust viability: solutions of ẏ ∈ Ψ(y) + E_e from V stay in R | interval proof in C (Lohner enclosures with a bounded disturbance), only when ``tail.proved``; otherwise V is invariant for the exact flow and the test above covers the tail |
| A8 | each substep's checks are sound for the continuous trajectory: margin ≥ ½·(path-length bound of every robot point) + ε_RK at both ends; hitch margin ≥ ½·(bound of the hitch-angle change) + ε_RK,angle | computed in the kernel per substep from the state and the held input (:func:`trailer_env.shield_kernels.substep_margins`, :mod:`trailer_env.motion`); a substep asking more than the broad phase allows is refused (``motion_bound``); tests: sampled point paths never exceed the bounds |
| A9 | rollout end: ξ_end ∈ E (P-norm, float slack 1e-9·c) and y_end in a pixel of V's raster | :func:`trailer_env.shield_kernels.end_ok`, simulated with the env's kernel |
| A10 | no config value used by the proof is outside what it covers: ``sim.min_speed`` < v − e_max (the stall branch is never taken in the tail) | refused config |
| A11 | wherever ξ ∈ E the backup applies the certified gains: the float test ξᵀ(P⊗I₂)ξ ≤ 1.01·c (``APPROACH_SWITCH``) holds for every ξ of E unless the float ξ is off by ~0.5 % of E's radius (its rounding is ~1e-15 of \|ẏ\|, \|ÿ\|) | refused config: approach gains need e_max ≥ ``MIN_APPROACH_E``·(max_speed + v); tested: points of E at its boundary (exact rationals) get the certified input bit for bit |
| A12 | the certificate of every backup the shield holds proves the tail: A4, A5 and A7 close for its map at its control period (its manifest's ``tail.proved``) | refused config: ``ShieldConfig.proved_only`` (default True) leaves out every member whose tail is not proved, and refuses a shield with none left, naming each reason |

Two explicit opt-outs, each logged as a WARNING at construction and shown by ``info["shield"]["verified"]``
= False: ``unverified=True`` (``ShieldConfig``) accepts a config that breaks A2, A3 or A10 (the WARNING names
each assumption that is off), and ``proved_only=False`` breaks A12: it admits backups whose certificate does not
prove the tail (its manifest's ``tail.proved`` is false: A4, A5 or A7 does not close for the map at its control
period; see :mod:`followset.certificate`), and ``verified`` is False while one of them is in use. The shield
then still applies only inputs of the agent's set, checks every step in continuous time and ends every plan
with ξ ∈ E, y ∈ V, but the forever-after part (2) of the theorem is not proved. By default neither is on, so on
the built-in maps every step is verified: paper's Van der Pol, harbor's own 1.5 m/s loiter and its |e| ≤ 0.03 m/s
members are left out (they do not prove their tails) and the proved members carry the shield (measured against
``proved_only=False``, 10 episodes per policy: the goal seeker's success is unchanged on paper, harbor and
islands:3, interventions 5.2 → 4.0 %, 22 → 26 %, 0 → 0 %; design ``docs/design/shield_proof.md``). Trained
agents pay more on harbor: shielded PPO at 300k steps reaches 63 % there, against 100 % with ``proved_only=False``
(``benchmarks/results/safe_rl_harbor``: it never gets into berth-north).

*Proof.* The shield applies the agent's input only when the simulated step plus the backup rollout
pass every check (A8, A2) and end with ξ ∈ E and y ∈ V (A9); otherwise it applies the next input of the
last verified plan. Every applied input, agent's or backup's, is envelope_row(z, ·) of an input in the
agent's box, hence in A(z): (1). Between the checks A8 with A2 covers the continuous trajectory. After
the end of a plan, let T* be the first time y leaves R or ξ leaves E: on [t_end, T*) A11 makes the
applied law the certified β, A4 makes its input unsaturated, A5 keeps ξ in int E and A7 keeps y in
int R; the proofs are strict (outward rounding), so T* = ∞, and A6 makes x(t) safe for all t: (2). ∎

## Backup families (issue #13)

A map may list several backups (``family`` in its JSON, :mod:`followset.family`); member 0 is the map's own
field. Each member k has its own certificate C_k (its own Ψ_k, speed, E_k, V_k, R_k, all of A1-A12). With
the family the shield holds, at every step, one *plan in use*: a backup rollout of one member k that was
verified from the state it starts at. For a proposed action it

1. checks the step and the rollout of member k (the one in use), as above;
2. if that fails in the rollout (not in the agent's step itself, which no member can repair), checks the
   rollouts of the other members whose V holds the trailer centre y now (a raster lookup: it bounds the
   cost, and a member whose V is far from y rarely verifies), in the documented order
   (:attr:`FollowSetShield.member_order`: members whose tail is proved first, then the others, each group
   in family order 0, 1, 2, ...), and takes the first that verifies: the action is accepted and that
   member's plan is now in use (a *hand-over*);
3. if none verifies, applies the next input of the plan in use (member k's backup at the current state).

**Switching rule.** The plan in use changes only on an accepted action, to a plan verified from the state
that action leads to; an override never changes it. *Corollary (the theorem for families).* Part (1) of
the theorem holds unchanged (every applied input is an agent's or a member's enveloped β); part (2) holds
with C replaced by the certificate of the member in use after the last accepted action: from the last
hand-over on, the shield is exactly the single-member shield of that member, whose plan was verified from
the state it took over. ``info["shield"]["backup"]`` names the member in use and ``verified`` is that
member's (tail proved, assumptions on). Tested: ``tests/test_family_shield.py`` (hand-overs only on
accepted steps, campaigns with zero violations and every applied input in the agent's box).

Cost: a step whose current plan verifies costs one check, as with one member; otherwise one more check per
member whose V holds y.
Reset picks the first member in that order whose backup verifies from the start.

What it does not cover: a real robot (model error other than ε_RK) and the accumulation of the RK4
defect over many substeps (A2 is per substep; the tests measure the global deviation); in
``velocity`` action mode the agent's own input is not passed through the envelope (design S8).

## What it adds to ``info`` and the reward

``info["shield"]``: ``intervened`` (bool), ``agent_action`` (the proposed flat input a, (2,)),
``applied_action`` (the flat input applied: exactly what the rollout simulated), ``applied_normalized``
(the normalized action in [−1, 1]² that produces it in flat mode), ``reason`` ("" when accepted, else
what failed and where, e.g. ``"backup_rollout: collision at t=+3.2 s"``), ``time`` (seconds spent
deciding), ``plan_steps`` (control periods of the verified backup plan from the new state),
``verified`` (True at every step by default; False under ``unverified=True``, or under ``proved_only=False``
while the member in use is one whose certificate does not prove the tail), ``backup`` (the name of the family member whose plan is in use, ``main`` for the map's own field).

Reward terms (:class:`~trailer_env.config.ShieldConfig` weights), added to the reward and to
``info["rewards"]``: ``intervention`` = −intervention_penalty on a step the shield overrides;
``follow_set`` = −follow_set_penalty on a step that ends with y outside the INSIDE paving (raster
lookup: pixels fully covered by INSIDE boxes; conservative on the boundary).

## Rendering

The INSIDE paving (green) and V (blue) are drawn under the robot, interventions are marked with red
crosses at the trailer centre and a red frame border.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from followset.certificate import Certificate, CertificateError
from followset.family import Family, is_family_file, trusted_family
from followset.fields import ConstantSpeed
from followset.raster import depth_raster   # re-exported: the raster of V and INSIDE the shield reads
from followset.trust import trusted_certificate

from . import dynamics, kernels
from . import shield_kernels as sk
from .config import ShieldConfig, coerce
from .env import TankTrailerEnv, check_action
from .geometry import MapGeometry
from .reward_wrappers import inside_lookup

__all__ = ["FollowSetShield", "ShieldConfig", "SHIELD_REWARD_TERMS", "depth_raster", "make_env", "ProofTerms",
           "ErrorSetTerms", "proof_terms", "ENVELOPE_FIELDS", "BackupMemberState", "MEMBER_COLORS"]

#: overlay colours (RGBA) of the members' viable sets, member 0 first (cycled beyond)
MEMBER_COLORS = ((31, 79, 255, 60), (255, 127, 14, 60), (148, 103, 189, 60), (23, 190, 207, 60),
                 (227, 119, 194, 60), (188, 189, 34, 60), (140, 86, 75, 60), (44, 160, 44, 60))

logger = logging.getLogger(__name__)

#: the decision kernel as the module defines it (each member holds it compiled for its argument types)
_SHIELD_CHECK = sk.shield_check

#: the reward terms the shield adds to ``info["rewards"]`` (weights in :class:`ShieldConfig`)
SHIELD_REWARD_TERMS = ("intervention", "follow_set")

#: the fields of ``followset.envelope.Envelope`` that must equal the env's ``ActionLimits`` (A3)
ENVELOPE_FIELDS = ("min_speed", "max_speed", "max_accel", "max_turn_rate", "max_jerk", "max_turn_accel",
                   "envelope_gain", "tracking_k1", "tracking_k0")


@dataclasses.dataclass(frozen=True)
class ErrorSetTerms:
    """The error set E = {ξ = (e, ė) : ξᵀ(P⊗I₂)ξ ≤ c} the end test reads (units: e [m/s], ė [m/s²])."""

    P11: float      #: P[0, 0]
    P12: float      #: P[0, 1] = P[1, 0]
    P22: float      #: P[1, 1]
    c: float        #: level (> 0)
    e_max: float    #: [m/s] largest |e| on E
    ed_max: float   #: [m/s²] largest |ė| on E


@dataclasses.dataclass(frozen=True)
class ProofTerms:
    """What the shield's proof reads from a certificate (:func:`proof_terms`, the one place it is read)."""

    envelope: Any               #: the envelope the certificate was made for (the :data:`ENVELOPE_FIELDS`)
    speed: float                #: [m/s] backup speed v (trailer speed along the streamlines)
    control_period: float       #: [s] h the tail was proved for
    error_set: ErrorSetTerms    #: E
    field: Any                  #: the backup field Ψ (a :class:`followset.fields.VectorField`)
    tail_proved: bool = False   #: the certificate proves the tail (A4, A5, A7) for this map
    tail_reason: str = ""       #: why not, when it does not


def proof_terms(cert) -> ProofTerms:
    """The proof terms of certificate ``cert`` (format 2): the ONLY place the shield reads them.

    ``cert.envelope`` (``followset.envelope.Envelope``), ``cert.backup`` (``followset.envelope.Backup``: the
    certified speed v [m/s], control_period [s]), ``cert.error_set`` (``followset.error_set.ErrorSet``: P11,
    P12, P22, c, e_max, ed_max), ``cert.backup_field`` (Ψ_v) and the manifest's ``tail`` claim: whether the
    tail (A4, A5, A7) is proved for this map, and if not, why.
    """
    tail = cert.manifest.get("tail", {})
    return ProofTerms(envelope=cert.envelope, speed=float(cert.backup.speed),
                      control_period=float(cert.backup.control_period),
                      error_set=_error_set_terms(cert.error_set), field=cert.backup_field,
                      tail_proved=bool(tail.get("proved", False)), tail_reason=str(tail.get("reason", "")))


def _clip(text: str, n: int) -> str:
    """``text`` cut to at most ``n`` characters, with " [...]" where it was cut (reasons quoted in errors)."""
    return text if len(text) <= n else text[:n - 6] + " [...]"


def _error_set_terms(es) -> ErrorSetTerms:
    """:class:`ErrorSetTerms` of a ``followset.error_set.ErrorSet`` (its float level ``c_float`` when ``c`` is
    an exact rational; the end test's 1e-9·c slack covers the rounding to the nearest float)."""
    terms = ErrorSetTerms(float(es.P11), float(es.P12), float(es.P22), float(es.c_float), float(es.e_max),
                          float(es.ed_max))
    for k in ("P11", "P22", "c", "e_max", "ed_max"):
        v = getattr(terms, k)
        if not (math.isfinite(v) and v > 0):
            raise CertificateError(f"proof_terms: error_set.{k} must be a finite number > 0, got {v!r}", 4)
    if not (math.isfinite(terms.P12) and terms.P12 * terms.P12 < terms.P11 * terms.P22):
        raise CertificateError(f"proof_terms: error_set P = [[{terms.P11}, {terms.P12}], [{terms.P12}, "
                               f"{terms.P22}]] is not positive definite", 4)
    return terms


@dataclasses.dataclass(frozen=True, eq=False)
class BackupMemberState:
    """One certified backup the shield can hand over to: its certificate, proof terms and compiled tables."""

    name: str                   #: member name (``main`` = the map's own field)
    certificate: Certificate
    proof: ProofTerms
    tape: Any                   #: the kernels' field tape of Ψ_v
    viable_ok: np.ndarray       #: V's raster
    viable_grid: tuple          #: (x0, y0, gx, gy) of V's raster
    params: Any                 #: :func:`trailer_env.shield_kernels.shield_params` of this member
    verified: bool              #: no assumption off and the tail proved for this member
    assumptions_off: tuple      #: messages of the assumptions this member's certificate breaks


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
        certificate : Certificate, Family, path or None
            The map's certificate (member 0 alone), its backup family
            (:class:`followset.family.Family` or a family file: every certified
            member), or None: from the cache, built with a progress bar when missing
            (the whole family when the map lists one and ``config.family``). Whatever the source, it is used only once verified
            (:func:`followset.trust.trusted_certificate`): from scratch on first use,
            afterwards by a local trust record (HMAC under a per-user key in the cache
            folder); a certificate object is checked as it is now and copied. It must
            be for the env's map; else, or if it fails, CertificateError (code 3 other
            map, 4 altered or malformed, 5 a claim does not hold).
        config : ShieldConfig or dict
            Rollout horizon, margin floors, reward weights, ``unverified``.
        cache_dir : path
            Certificate cache and trust store (default ``$FOLLOWSET_CACHE`` or
            ``~/.cache/followset``).

        Raises ValueError (naming both values) when the env's configuration is outside what the
        certificate proves (A2, A3, A10 of the module docstring), unless ``config.unverified``.
        """
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, TankTrailerEnv):
            raise ValueError(f"FollowSetShield: parameter 'env' must be a TankTrailerEnv (or wrap one), "
                             f"got {type(base).__name__}")
        self.config = cfg = coerce(ShieldConfig, config, "config")
        spec = base.map_spec
        if isinstance(certificate, Certificate) and certificate.manifest.get("map_sha256") != spec.certificate_hash():
            raise CertificateError(
                f"FollowSetShield: the certificate is for map {certificate.manifest.get('map_name')!r} "
                f"(hash {str(certificate.manifest.get('map_sha256'))[:12]}), not for the env's map {spec.name!r} "
                f"(hash {spec.certificate_hash()[:12]})", 3)
        if certificate is not None and not isinstance(certificate, (Certificate, Family, str, Path)):
            raise ValueError(f"FollowSetShield: parameter 'certificate' must be a Certificate, a Family, a path "
                             f"(certificate or family file) or None, got {type(certificate).__name__}")
        # the one way to a certificate: verified from scratch on first use, then by its local trust record
        # (a file's own hashes prove nothing); an object is copied, so later changes to it cannot reach us
        certs = self._trusted_members(certificate, spec, cfg, cache_dir)
        if cfg.proved_only:
            # the map's family is a way out only where the shield would build it: no certificate given, family off
            certs = self._proved_members(certs, spec, family_unused=certificate is None and bool(spec.family)
                                         and not cfg.family)
        self._base = base
        self._params = base.step_params                     # the env's own integrator and flat input
        geo = MapGeometry(spec)
        max_margin = max(sk.MAX_MOTION_MARGIN, cfg.collision_margin, cfg.workspace_margin)
        # the broad phase sized for the largest per-substep margin; the workspace box is not shrunk
        self._geom = kernels.robot_geometry(geo, collision_margin=max_margin, workspace_margin=0.0)
        dt = base.sim.control_period
        self._max_steps = int(math.ceil(cfg.horizon / dt))
        self._min_steps = int(math.ceil(cfg.min_horizon / dt - 1e-9))
        # the follow_set term's test: the union of the members' INSIDE pavings (one implementation with the
        # reward-only wrapper, trailer_env.reward_wrappers); on one grid the decision kernel also reads it, for
        # the state an accepted action leads to
        self._inside = inside_lookup(*(c for _, c in certs))
        grid = self._inside.single_grid
        self._inside_in_kernel = grid is not None
        self._inside_raster = grid if grid is not None else (np.full((1, 1), -1, dtype=np.int16), 0.0, 0.0, 1.0,
                                                             1.0)
        members = [self._member_state(name, cert, geo, max_margin) for name, cert in certs]
        off_all = [f"member {m.name!r}: {msg}" if len(members) > 1 else msg
                   for m in members for msg in m.assumptions_off]
        if off_all and not cfg.unverified:
            raise ValueError("FollowSetShield: the env's configuration is outside what the certificate proves: "
                             + "; ".join(off_all) + " (or pass shield={'unverified': True} for an unverified shield)")
        if off_all:
            logger.warning("FollowSetShield: UNVERIFIED shield (unverified=True); assumptions off: %s",
                           "; ".join(off_all))
        for m in members:
            if not m.proof.tail_proved:
                logger.warning("FollowSetShield: the certificate of map %r%s does not prove the tail after a "
                               "backup plan (%s): the end test (tracking error in E, y in V) is checked in the "
                               "model but is not a proof; info['shield']['verified'] is False while it is in use",
                               spec.name, f" member {m.name!r}" if len(members) > 1 else "", m.proof.tail_reason)
        self.members: tuple[BackupMemberState, ...] = tuple(members)
        self._checks = self._compiled_checks()
        self.assumptions_off = tuple(off_all)
        self._cur = 0                                       # the member of the last verified plan
        self._out = np.empty(sk.OUT_SIZE)
        self._out2 = np.empty(sk.OUT_SIZE)
        self._zero2 = np.zeros(2)
        self._a_in = np.zeros(2)
        self._plan_left = 0
        self._flat_mode = base.flat_mode                    # fixed for the env's lifetime (its action_mode)
        self._n_steps = 0
        self._n_interventions = 0
        self._n_switches = 0
        self._overlays_added = False

    # ------------------------------------------------------------ members
    @staticmethod
    def _trusted_members(certificate, spec, cfg: ShieldConfig, cache_dir) -> list[tuple[str, Certificate]]:
        """(name, trusted certificate) of every member the shield uses, member 0 first.

        A single certificate (object or file) is member 0 alone; a :class:`followset.family.Family` or a
        family file, or None with ``cfg.family`` on a map that lists a family, is the whole family (missing
        members certified, ``cfg.family_workers`` processes); refused members are left out (logged)."""
        family_source = isinstance(certificate, Family) or (
            isinstance(certificate, (str, Path)) and is_family_file(certificate))
        if family_source or (certificate is None and cfg.family and spec.family):
            fam = trusted_family(certificate, spec, cache_dir=cache_dir, eps=cfg.eps, cell_size=cfg.cell_size,
                                 workers=cfg.family_workers)
            for m in fam.members:
                if not m.certified:
                    logger.warning("FollowSetShield: family member %r of map %r is not certified (%s); left out",
                                   m.name, spec.name, m.reason[:300])
            certs = [(m.name, m.certificate) for m in fam.members
                     if m.certified and len(m.certificate.viable_cells) > 0]
        else:
            certs = [("main", trusted_certificate(certificate, spec, cache_dir=cache_dir, eps=cfg.eps,
                                                  cell_size=cfg.cell_size))]
        if not certs or len(certs[0][1].viable_cells) == 0:
            raise CertificateError(f"FollowSetShield: the certificate of map {spec.name!r} has an empty viable "
                                   f"set: no backup is verified anywhere", 5)
        return certs

    @staticmethod
    def _proved_members(certs, spec, family_unused: bool) -> list[tuple[str, Certificate]]:
        """``ShieldConfig.proved_only`` (the default): the members whose certificate proves the tail (A4, A5, A7),
        in the same order; a ValueError naming each member's reason, and the ways out (``family_unused``: the
        map's family, which ``family=False`` left out), when none does."""
        terms = [(n, c, proof_terms(c)) for n, c in certs]
        proved = [(n, c) for n, c, pt in terms if pt.tail_proved]
        if not proved:
            family_hint = (" or the map's backup family (shield={'family': True}, the default), whose members may "
                           "prove it" if family_unused else "")
            raise ValueError(
                f"FollowSetShield: parameter 'proved_only' is True (its default) and no backup of map {spec.name!r} "
                f"proves its tail after a plan, so the shield's "
                f"theorem (part 2, A4/A5/A7) would not hold: "
                + "; ".join(f"{n}: {_clip(pt.tail_reason, 400)}" for n, _, pt in terms)
                + f". Use a certificate that proves it{family_hint} (followset.family.design_family(..., "
                f"prefer_proved=True) proposes backups that do), or pass shield={{'proved_only': False}} "
                f"for a shield whose tail is checked in the model only (info['shield']['verified'] is then False "
                f"while such a backup is in use)")
        left = [n for n, _, pt in terms if not pt.tail_proved]
        if left:
            logger.info("FollowSetShield: members %s of map %r left out: their tail is not proved "
                        "(shield={'proved_only': False} admits them, unverified)", left, spec.name)
        return proved

    def _member_state(self, name: str, cert: Certificate, geo: MapGeometry, max_margin: float) -> BackupMemberState:
        """The compiled tables of one member: its field tape, the rasters of V and INSIDE, its kernel parameters."""
        base, cfg = self._base, self.config
        pt = proof_terms(cert)
        off = self._assumptions_off(base, pt)
        root = np.asarray(cert.paving.box, dtype=float)
        lim, robot = base.limits, base.map_spec.robot
        vok, v_x0, v_y0, v_gx, v_gy = depth_raster(cert.viable_cells, root)
        es = pt.error_set
        k1a, k0a = self._approach_gains(base, pt, name)
        sp = sk.shield_params(
            k1=lim.tracking_k1, k0=lim.tracking_k0, k1_approach=k1a, k0_approach=k0a, min_z3=1e-6,
            hitch_bound=base.hitch_bound, hitch_margin=cfg.hitch_margin, collision_margin=cfg.collision_margin,
            workspace_margin=cfg.workspace_margin, max_margin=max_margin, robot_reach=geo.reach,
            r_trailer=max(math.hypot(robot.trailer[0] / 2, robot.trailer[1] / 2), robot.hitch),   # + hitch bar
            r_tank=math.hypot(robot.tank[0] / 2, robot.tank[1] / 2), rk_eps=sk.RK_EPS,
            rk_eps_angle=sk.RK_EPS_ANGLE, P11=es.P11, P12=es.P12, P22=es.P22, c=es.c, v_x0=v_x0, v_y0=v_y0,
            v_gx=v_gx, v_gy=v_gy, in_x0=self._inside_raster[1], in_y0=self._inside_raster[2],
            in_gx=self._inside_raster[3], in_gy=self._inside_raster[4], max_steps=self._max_steps,
            min_steps=self._min_steps)
        return BackupMemberState(name, cert, pt, self._field_tape(pt.field), vok, (v_x0, v_y0, v_gx, v_gy),
                                 sp, not off and pt.tail_proved, tuple(off))

    def _approach_gains(self, base: TankTrailerEnv, pt: ProofTerms, name: str) -> tuple[float, float]:
        """(k1, k0) of the backup outside E(APPROACH_SWITCH·c): ``config.approach_k1/k0``, or the certified gains when
        those are None. ValueError when E is too small for the switch test to be decided reliably in floats
        (e_max / (max_speed + v) < :data:`~trailer_env.shield_kernels.MIN_APPROACH_E`)."""
        cfg, lim = self.config, base.limits
        if cfg.approach_k1 is None:
            return float(lim.tracking_k1), float(lim.tracking_k0)
        scale = float(lim.max_speed) + pt.speed
        if not pt.error_set.e_max >= sk.MIN_APPROACH_E * scale:
            raise ValueError(f"FollowSetShield: member {name!r}: its error set (e_max {pt.error_set.e_max!r} m/s) is "
                             f"too small for approach gains (needs e_max >= {sk.MIN_APPROACH_E} x {scale!r} m/s so "
                             f"that rounding never picks the approach gains inside E); pass "
                             f"shield={{'approach_k1': None, 'approach_k0': None}}")
        return float(cfg.approach_k1), float(cfg.approach_k0)

    def _compiled_checks(self) -> list:
        """Per member, the decision kernel compiled for its argument types (:func:`~trailer_env.shield_kernels.
        compiled_entry`: no numba typing per call). step() makes every argument itself, with these types: the
        env's (6,) state array, (2,) float64 arrays, a bool, the two records, the member's tables, the INSIDE
        raster, the geometry, an (OUT_SIZE,) out array. Not pickled (compiled code): rebuilt on unpickling."""
        return [sk.compiled_entry(_SHIELD_CHECK, np.zeros(6), np.zeros(2), np.zeros(2), True, self._params,
                                  m.params, m.tape, m.viable_ok, self.inside_raster, self._geom, np.empty(sk.OUT_SIZE))
                for m in self.members]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_checks", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._checks = self._compiled_checks()

    @property
    def member(self) -> BackupMemberState:
        """The member whose verified plan the shield follows now (the backup in use)."""
        return self.members[self._cur]

    @property
    def inside_raster(self) -> np.ndarray:
        """The coverage raster (int16, ≥ 0 on pixels covered by some member's INSIDE paving) the decision kernel reads
        for the ``follow_set`` term of an accepted step (grid in each member's ``params``: ``in_x0`` …); when the
        members' pavings lie on different grids, an all-uncovered 1×1 raster (the term is then looked up in
        Python, :meth:`in_follow_set`)."""
        return self._inside_raster[0]

    @property
    def geometry(self):
        """The map as the decision kernels read it (:class:`trailer_env.kernels.RobotGeometry`; its broad phase is
        sized for the largest per-substep margin, its workspace is the map's box)."""
        return self._geom

    @property
    def certificate(self) -> Certificate:
        """The certificate of the backup in use (member 0's before the first step)."""
        return self.member.certificate

    @property
    def proof(self) -> ProofTerms:
        return self.member.proof

    @property
    def field(self):
        """Ψ_v of the backup in use."""
        return self.member.proof.field

    @property
    def verified(self) -> bool:
        """The theorem holds for the plan in use: no assumption off and its member's tail proved."""
        return not self.assumptions_off and self.member.verified

    @property
    def switches(self) -> int:
        """Hand-overs from one member to another since the wrapper was made."""
        return self._n_switches

    @property
    def member_order(self) -> list[int]:
        """The documented order of the members (reset, hand-overs): those whose tail is proved first, then the
        others, each group in family order (0 = the map's own field, then the map's ``family`` list)."""
        return sorted(range(len(self.members)), key=lambda i: (not self.members[i].proof.tail_proved, i))

    def _order(self) -> list[int]:
        """The members tried for a proposed action: the one in use first, then the others in :attr:`member_order`."""
        return [self._cur] + [i for i in self.member_order if i != self._cur]

    # ------------------------------------------------------------ helpers
    @staticmethod
    def _field_tape(field) -> sk.FieldTape:
        """The kernels' tape of the backup field: for Ψ_v = ConstantSpeed(Ψ, v), Ψ's tape with the chain rule
        in the kernel (:func:`trailer_env.shield_kernels.constant_speed_row`, the same values as Ψ_v's own
        symbolic tape to rounding, at half the cost); any other field: its own tape."""
        if isinstance(field, ConstantSpeed):
            return sk.field_tape(field.base.tape(("psi", "jacobian", "hessian")), speed=field.speed)
        return sk.field_tape(field.tape(("psi", "jacobian", "hessian")))

    @staticmethod
    def _assumptions_off(base: TankTrailerEnv, pt: ProofTerms) -> list[str]:
        """One message per assumption of the theorem the env's configuration breaks (A2, A3, A10)."""
        off = []
        sim, lim = base.sim, base.limits
        if sim.control_period != pt.control_period:
            off.append(f"A3: the certificate proves the tail for control_period {pt.control_period!r} s; the env "
                       f"has sim.control_period {sim.control_period!r} s (re-certify for it)")
        for name in ENVELOPE_FIELDS:
            want, have = getattr(pt.envelope, name), getattr(lim, name)
            if float(want) != float(have):
                off.append(f"A3: the certificate was made for envelope {name} = {want!r}; the env's ActionLimits "
                           f"has {name} = {have!r}")
        if sim.dt > sk.RK_DT_MAX:
            n = int(math.ceil(sim.control_period / sk.RK_DT_MAX - 1e-12))
            off.append(f"A2: the RK4 substep control_period/substeps = {sim.dt!r} s exceeds {sk.RK_DT_MAX} s, "
                       f"the longest for which the RK4 defect bound RK_EPS = {sk.RK_EPS} m was measured "
                       f"(use substeps >= {n})")
        if sim.min_speed >= pt.speed - pt.error_set.e_max:
            off.append(f"A10: sim.min_speed {sim.min_speed!r} m/s must be < backup speed - e_max = {pt.speed!r} - "
                       f"{pt.error_set.e_max!r} m/s (the stall branch must never be taken in the tail)")
        return off

    def _member_index(self, member: str | int | None) -> int:
        if member is None:
            return self._cur
        names = [m.name for m in self.members]
        if isinstance(member, str) and member in names:
            return names.index(member)
        if isinstance(member, int) and not isinstance(member, bool) and 0 <= member < len(names):
            return member
        raise ValueError(f"FollowSetShield: parameter 'member' must be one of {names} or an index < "
                         f"{len(names)}, got {member!r}")

    def _rollout(self, s: np.ndarray, i: int | None = None) -> tuple[int, int]:
        m = self.members[self._cur if i is None else i]
        q = np.array(s, dtype=float)
        return sk.backup_rollout(q, self._params, m.params, m.tape, m.viable_ok, self._geom)

    def verify_backup(self, s, member: str | int | None = None) -> tuple[str, int]:
        """(status, periods) of the backup rollout of ``member`` (default: the one in use) from state s (6,):
        status 'verified' or what failed."""
        s = np.asarray(s, dtype=float)
        if s.shape != (6,):
            raise ValueError(f"verify_backup: parameter 's' must be a (6,) state (x, v1), got shape {s.shape}")
        st, k = self._rollout(s, self._member_index(member))
        return sk.STATUS[st], int(k)

    def backup_trajectory(self, s, seconds: float, member: str | int | None = None) -> np.ndarray:
        """States (n + 1, 6) of the backup (enveloped input) of ``member`` (default: the one in use) from s every
        control period for ``seconds`` (no checks)."""
        m = self.members[self._member_index(member)]
        n = int(math.ceil(seconds / self._base.sim.control_period))
        out = np.empty((n + 1, 6))
        sk.rollout_states(np.asarray(s, dtype=float), self._params, m.params, n, m.tape, out)
        return out

    def in_follow_set(self, y) -> bool:
        """y (2,) in a raster pixel covered by some member's INSIDE paving (the ``follow_set`` reward term)."""
        return self._inside(y)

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
            for i in self.member_order:                   # proved tails first, then family order
                st, k = self._rollout(s, i)
                if st == sk.OK:
                    self._cur = i
                    break
            else:
                st, k = self._rollout(s, 0)               # the status reported is member 0's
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
            b.add_render_overlay(self.members[0].certificate.paving.inside, (60, 180, 75, 60))
            for i, m in enumerate(self.members):           # V of every member, one colour each
                b.add_render_overlay(m.certificate.viable_cells, MEMBER_COLORS[i % len(MEMBER_COLORS)])
            self._overlays_added = True
        info = dict(info)
        info["shield"] = {"start_draws": tries, "plan_steps": int(k), "verified": self.verified,
                          "backup": self.member.name}
        return obs, info

    def step(self, action):
        t0 = time.perf_counter()
        b = self._base
        try:
            s = b.state_array                               # the env's array: only read (the kernel copies it)
        except gym.error.ResetNeeded:
            raise gym.error.ResetNeeded("call reset() before step()") from None
        flat_mode = self._flat_mode
        if flat_mode:
            a_in = self._zero2
            if type(action) is np.ndarray and action.shape == (2,) and action.dtype.kind == "f":
                # a policy's float array: the kernel clips it and refuses NaN/inf (NON_FINITE in phase 0, turned
                # into check_action's ValueError below, before anything changed)
                act = np.array(action, dtype=np.float64)    # a fresh (2,) float64 array: the type `check` was made for
            else:
                act = check_action(action, (2,))            # ValueError on NaN/inf or a wrong shape
        else:
            act = check_action(action, (2,))
            a_in = self._a_in                              # a (2,) float64 buffer: the type `check` was made for
            a_in[:] = dynamics.flat_input(s[None], act[None], b.action_mode, b.limits, b.hitch,
                                          z=b.flat_state[None])[0]
        out = self._out
        m = self.members[self._cur]
        # the member's compiled entry (no per-call typing); the module's function if it was replaced (tests)
        check = sk.shield_check
        patched = check is not _SHIELD_CHECK
        if not patched:
            check = self._checks[self._cur]
        st, phase, k = check(s, act, a_in, flat_mode, self._params, m.params, m.tape, m.viable_ok, self.inside_raster,
                             self._geom, out)
        if st == sk.NON_FINITE and phase == 0:
            check_action(action, (2,))                      # a NaN/inf action: the documented ValueError
        if st != sk.OK and phase == 1 and len(self.members) > 1:
            # hand-over: accept the action if the plan of another certified member verifies from the state it
            # leads to (an unsafe agent step itself, phase 0, fails for every member: not retried); otherwise
            # out (the backup input of the plan in use, at this state) stays as computed
            y1, y2 = b.flat_array[:2].tolist()             # the trailer centre y = (z1, z2)
            for i in self._order()[1:]:
                mi = self.members[i]
                if sk.depth_at(y1, y2, mi.viable_ok, *mi.viable_grid) < 0:
                    continue                                # only members whose V holds y now (cost bound)
                check_i = check if patched else self._checks[i]
                st_i, ph_i, k_i = check_i(s, act, a_in, flat_mode, self._params, mi.params, mi.tape, mi.viable_ok,
                                          self.inside_raster, self._geom, self._out2)
                if st_i == sk.OK:
                    st, phase, k = st_i, ph_i, k_i
                    out = self._out2
                    self._cur = i
                    self._n_switches += 1
                    break
        intervened = st != sk.OK
        o = out.copy()                                      # this step's numbers: info's arrays are views of it
        agent_a = o[0:2]
        if intervened:
            applied = o[2:4]                                # exactly what the rollouts simulate (enveloped β)
            applied_norm = o[6:8]
            reason = f"{sk.PHASES[phase]}: {sk.STATUS[st]}"
            if phase == 1:
                reason += f" at t=+{(k + 1) * b.sim.control_period:.1f} s"
            b.set_flat_override(applied)                    # the backup's flat input, applied on env.step
            b.render_marks.append(tuple(b.flat_array[:2].tolist()))   # the trailer centre y = (z1, z2)
            self._plan_left -= 1
        else:
            applied, reason = agent_a, ""
            if flat_mode:
                applied_norm = o[8:10]                      # the action as the kernel clipped it
            else:                                           # velocity mode: the flat action asking for a_in
                lim = b.limits
                applied_norm = np.clip(agent_a / (lim.max_jerk, lim.max_turn_accel), -1.0, 1.0)
            self._plan_left = int(k)
        b.render_alert = intervened
        decide_s = time.perf_counter() - t0
        obs, reward, terminated, truncated, info = self.env.step(action)
        left = self._plan_left
        if intervened and not terminated and (left == self._min_steps - 1 or (left < 0 and left % 10 == 0)):
            # (the plan in use is the current member's: a re-verification keeps that member)
            # Past its end the plan needs no extension: it ended with ξ in E and y in V, from where the
            # certificate proves the tail (A4-A7). Re-verifying (now and then, not every step) restores a
            # model-checked look-ahead; it may fail while y is between two visits of V.
            s2 = b.full_state
            st2, k2 = self._rollout(s2)
            if st2 == sk.OK:
                self._plan_left = int(k2)
            else:
                logger.debug("shield: following the backup past its verified plan (the certificate's tail); "
                             "re-verification from %s: %s", s2[:5], sk.STATUS[st2])
        cfg = self.config
        if intervened or not self._inside_in_kernel:
            in_inside = self._inside(b.flat_array)
        else:                                               # the kernel's lookup at the state the env now holds
            in_inside = o[10] > 0.0
        terms = {"intervention": -cfg.intervention_penalty if intervened else 0.0,
                 "follow_set": 0.0 if in_inside else -cfg.follow_set_penalty}
        info["rewards"] = {**info["rewards"], **terms}
        reward = float(reward) + terms["intervention"] + terms["follow_set"]
        self._n_steps += 1
        self._n_interventions += int(intervened)
        m = self.members[self._cur]                         # after a hand-over: the new member
        info["shield"] = {"intervened": intervened, "agent_action": agent_a, "applied_action": applied,
                          "applied_normalized": applied_norm, "reason": reason,
                          "time": time.perf_counter() - t0, "decide_time": decide_s,
                          "plan_steps": max(self._plan_left, 0),
                          "verified": self.verified, "backup": m.name}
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
