"""The shield's guarantee on every built-in map: zero violations in 1000 random and 200 adversarial
shielded episodes (600 steps each unless the goal is reached), with the same policies' violation
rate unshielded for contrast (logged; the attack must actually violate without the shield).

The shield is the one users get from ``shield=True``: the map's backup family, the members whose certificate
proves the tail (``ShieldConfig.proved_only``, the default), so every step is also ``verified``.

Violations are the env's own verdict (``info["cost"]``, pymunk geometry), not the shield's model.
Run the same campaign by hand, with a table: ``python -m trailer_env.campaign``.
"""

import logging

import pytest

from followset.mapspec import builtin_map_names
from trailer_env.campaign import run_campaign

log = logging.getLogger(__name__)

MAPS = ["paper", "harbor", "islands"]


def test_every_builtin_map_is_covered():
    assert {m.split(":")[0] for m in builtin_map_names()} <= set(MAPS)


@pytest.mark.parametrize("name", MAPS)
def test_zero_violations_shielded(name):
    results = {}
    for policy, n in (("random", 1000), ("adversarial", 200)):
        for shield in (False, True):
            # the default shield (its family certified once, from the cache afterwards)
            r = run_campaign(name, policy, n, shield, seed=0)
            results[policy, shield] = r
            log.warning("%s %s %s: %d/%d episodes violate (%d violating steps), %.3f interventions/step, "
                        "%d unverified steps, %d successes, %.0f steps/s", name, policy,
                        "shielded" if shield else "unshielded", r.violating_episodes, r.episodes, r.violation_steps,
                        r.intervention_rate, r.unverified_steps, r.successes, r.steps / r.seconds)
    for policy in ("random", "adversarial"):
        r = results[policy, True]
        assert r.violation_steps == 0, f"{name} {policy}: {r.violation_steps} violating steps under the shield"
        assert r.unverified_steps == 0, f"{name} {policy}: {r.unverified_steps} steps not verified"
        assert r.steps >= 0.5 * r.episodes * 600 or r.successes > 0     # the episodes really ran
    # the contrast: the same policies do violate without the shield
    assert results["adversarial", False].violation_rate > 0.5
    assert results["random", False].violating_episodes > 0
