"""followset.family.candidate_loiters: the loiters a generated family starts from (issue #13). Geometry only, no
certificate: every property here is what its docstring promises."""

import math

import numpy as np
import pytest

from followset.family import FREE_LOITER_RADII, candidate_loiters
from followset.fields import Loiter
from followset.mapspec import load_map, loiter_clearance


@pytest.mark.parametrize("name", ["paper", "harbor", "islands:3"])
def test_candidates_keep_their_clearance_radii_and_backup(name):
    spec = load_map(name)
    cands = candidate_loiters(spec, speed=1.0, error_radius=0.03)
    assert cands and len({m.name for m in cands}) == len(cands)
    free = [m for m in cands if m.name.startswith("free")]
    goal = [m for m in cands if m.name.startswith("goal")]
    assert len(free) <= 12 and len(goal) <= 4 * len(spec.goals)
    for m in cands:
        assert isinstance(m.field, Loiter) and m.field.speed == 1.0
        assert m.backup.speed == 1.0 and m.backup.error_radius == 0.03
    for m in free:
        assert m.field.radius in FREE_LOITER_RADII
        assert loiter_clearance(spec, m.field.center, m.field.radius) >= 3.0
    radii = [m.field.radius for m in free]
    assert radii == sorted(radii, reverse=True)                 # the largest (the tail closes there) first
    for i, a in enumerate(free):                                 # spread out: no near twin of one radius
        for b in free[i + 1:]:
            if a.field.radius == b.field.radius:
                d = math.dist(a.field.center, b.field.center)
                assert d >= max(a.field.radius, 8.0) - 1e-9
    for m in goal:                                               # through a goal centre, clear of everything
        gi = int(m.name.split("-")[0][len("goal"):])
        g = spec.goals[gi]
        assert math.dist(m.field.center, g.center) == pytest.approx(m.field.radius, abs=5e-3)
        assert loiter_clearance(spec, m.field.center, m.field.radius) >= 1.5 - 5e-3
    for gi in range(len(spec.goals)):                            # both directions around each goal
        dirs = [m.field.clockwise for m in goal if m.name.startswith(f"goal{gi}-")]
        if len(dirs) >= 2:
            assert dirs[0] is False and dirs[1] is True


def test_paper_candidates_offer_the_radii_whose_tail_closes_first():
    """On paper the first free candidates are 18 m and 15 m loiters (their tails close, 13 m ones do not: the
    measurement FREE_LOITER_RADII cites), and a radius list without 15 m offers 13 m right after 18 m."""
    spec = load_map("paper")
    free = [m.field.radius for m in candidate_loiters(spec) if m.name.startswith("free")]
    assert free[:3] == [18.0, 15.0, 15.0]
    old = [m.field.radius for m in candidate_loiters(spec, free_radii=(6.0, 9.0, 13.0, 18.0))
           if m.name.startswith("free")]
    assert old[:2] == [18.0, 13.0]
    assert np.all(np.diff(free) <= 0)


def test_tight_twins_of_the_candidates_large_enough_to_prove():
    """``tight_backup``: after the plain candidates, a ``-tight`` twin (same circle, that backup) of each one of
    radius >= TIGHT_MIN_RADIUS; a value that is not a Backup is refused, naming the parameter."""
    from followset.family import TIGHT_MIN_RADIUS
    from followset.mapspec import ISLANDS_TIGHT_BACKUP
    spec = load_map("islands:3")
    plain = candidate_loiters(spec)
    both = candidate_loiters(spec, tight_backup=ISLANDS_TIGHT_BACKUP)
    assert [m.name for m in both[:len(plain)]] == [m.name for m in plain]
    twins = both[len(plain):]
    large = [m for m in plain if m.field.radius >= TIGHT_MIN_RADIUS]
    assert twins and len(large) < len(plain)                     # the radius rule leaves some out
    assert [t.name for t in twins] == [f"{m.name}-tight" for m in large]
    for t, m in zip(twins, large):
        assert t.field.to_dict() == m.field.to_dict() and t.backup == ISLANDS_TIGHT_BACKUP
    with pytest.raises(ValueError, match="'tight_backup'"):
        candidate_loiters(spec, tight_backup=0.9)
