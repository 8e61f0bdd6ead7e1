"""The tail after a backup plan, tested where it is not (yet) proved (issue #12, design §3).

The shield ends every plan with the tracking error ξ = (e, ė) in the certificate's error set
E = {ξᵀ(P⊗I₂)ξ ≤ c} and y in V. The theorem's tail — E stays invariant under the zero-order hold and y
stays in the follow set — is proved by the certificate only where ``tail.proved`` holds; on paper's and
harbor's own fields the interval bound does not close (``docs/design/shield_proof.md``, status), and the default
shield leaves them out (``ShieldConfig.proved_only``). This test measures the
assumption directly, with the env's own integrator and the enveloped backup: from random states on the
*boundary* of E (y in V), 300 s backup rollouts must keep ξ in E at every control period, y in the INSIDE
paving, and every constraint satisfied. It can fail: an error set too small for the ZOH disturbance, or a
backup whose input the envelope clips, leaves E within seconds (checked on paper with an E shrunk 50×).
The same rollouts with the certified gains everywhere are the same bit for bit: in the tail the backup never
uses its approach gains (A11 of :mod:`trailer_env.shield`).
"""

from __future__ import annotations

import numpy as np
import pytest

import gymnasium as gym

import trailer_env  # noqa: F401
from followset import model
from followset.controller import TrackingController
from trailer_env import shield_kernels as sk
from trailer_env.geometry import MapGeometry
from trailer_env.shield import FollowSetShield

SECONDS = 300.0
STARTS = 6


def _edge_states(sh, rng, n, scale=1.0):
    """n states with y at random V cell centres and ξ on the boundary of scale·E (random 4-d directions)."""
    cert, es = sh.certificate, sh.proof.error_set
    field = sh.proof.field
    hitch = sh.unwrapped.hitch
    P = np.array([[es.P11, es.P12], [es.P12, es.P22]])
    out = []
    cells = cert.viable_cells
    while len(out) < n:
        y = cells[rng.integers(len(cells))].mean(axis=1)
        u = rng.normal(size=4)
        e, ed = u[:2], u[2:]
        q = P[0, 0] * e @ e + 2 * P[0, 1] * e @ ed + P[1, 1] * ed @ ed
        s = np.sqrt(scale * scale * es.c * (1 - 1e-6) / q)
        e, ed = e * s, ed * s
        yd = field(y[None])[0] + e
        ydd = field.jacobian(y[None])[0] @ yd + ed
        z3 = float(np.hypot(*yd))
        w = yd / z3
        wp = np.array([-w[1], w[0]])
        z = np.array([y[0], y[1], z3, w @ ydd, np.arctan2(w[1], w[0]), wp @ ydd / z3])
        x, v1 = model.state_from_flat(z[None], hitch)
        out.append(np.concatenate([x[0], v1]))
    return out


def _certified_gains_trajectory(sh, s0, seconds):
    """The backup's states from s0 as :meth:`FollowSetShield.backup_trajectory`, but with the certified gains
    everywhere (no approach gains, A11)."""
    m = sh.member
    same = m.params.copy()
    same[0]["k1_approach"], same[0]["k0_approach"] = same[0]["k1"], same[0]["k0"]
    n = int(np.ceil(seconds / sh.unwrapped.sim.control_period))
    out = np.empty((n + 1, 6))
    sk.rollout_states(np.asarray(s0, dtype=float), sh.unwrapped.step_params, same, n, m.tape, out)
    return out


def _tail(sh, s0, seconds):
    """max over the rollout of ξᵀ(P⊗I)ξ / c, whether y left INSIDE, whether a constraint was violated."""
    es = sh.proof.error_set
    hitch = sh.unwrapped.hitch
    S = sh.backup_trajectory(s0, seconds)
    # A11: on the tail (ξ in E) the backup applies the certified gains, so the approach gains change nothing
    np.testing.assert_array_equal(S, _certified_gains_trajectory(sh, s0, seconds))
    ctrl = TrackingController(sh.proof.field, hitch=hitch, k1=sh.unwrapped.limits.tracking_k1,
                              k0=sh.unwrapped.limits.tracking_k0)
    z = model.flat_from_state(S[:, :5], S[:, 5], hitch)
    e, ed = ctrl.errors(z)
    q = es.P11 * (e * e).sum(1) + 2 * es.P12 * (e * ed).sum(1) + es.P22 * (ed * ed).sum(1)
    left = [not sh.in_follow_set(p) for p in z[:, :2]]
    geo = MapGeometry(sh.unwrapped.map_spec)
    bad = (geo.collision_depth(S[:, :5]) < 0) | geo.outside_workspace(S[:, :5]) \
        | (np.abs(model.wrap_angle(S[:, 2] - S[:, 3])) > sh.unwrapped.hitch_bound)
    return float(np.max(q / es.c)), bool(np.any(left)), bool(np.any(bad))


@pytest.mark.parametrize("name", ["paper", "harbor", "islands:3"])
def test_long_backup_rollouts_from_the_edge_of_E_stay_in_E(name):
    # member 0 (the map's own field) alone: this test is about that certificate's E (the family's loiters
    # are covered by tests/test_family.py); paper's and harbor's do not prove their tails, hence the opt-in
    env = gym.make("TankTrailer-v0", map=name, shield={"family": False, "proved_only": False})
    sh = env
    while not isinstance(sh, FollowSetShield):
        sh = sh.env
    env.reset(seed=0)
    rng = np.random.default_rng(7)
    for s0 in _edge_states(sh, rng, STARTS):
        worst, left, bad = _tail(sh, s0, SECONDS)
        assert worst <= 1.0 + 1e-9, f"{name}: the tracking error left E (max ξᵀPξ/c = {worst:.4f}) from {s0}"
        assert not left, f"{name}: y left the INSIDE paving within {SECONDS} s from {s0}"
        assert not bad, f"{name}: a constraint was violated within {SECONDS} s from {s0}"
    assert sh.config.approach_k1 != sh.unwrapped.limits.tracking_k1            # the comparison above bites:
    s_out = _edge_states(sh, rng, 1, scale=3.0)[0]                             # from outside E they differ
    assert not np.array_equal(sh.backup_trajectory(s_out, 2.0), _certified_gains_trajectory(sh, s_out, 2.0))
    if name == "paper":
        # the test can fail: on the Van der Pol field the ZOH disturbance is large enough to push ξ out of
        # a 50× smaller E (on the Loiter maps' circles the steady inputs are constant and it is ~0)
        worst = max(_tail(sh, s0, 20.0)[0] for s0 in _edge_states(sh, rng, 3, scale=0.02)) / 0.02 ** 2
        assert worst > 1.0, f"{name}: even E/50 looks invariant ({worst:.3f}): the check would not bite"
    env.close()
