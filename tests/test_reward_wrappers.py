"""trailer_env.reward_wrappers: the follow-set reward term without the shield.

Uses the cached, trusted certificate of ``paper`` (as the shield tests do): no certification from scratch.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import trailer_env  # noqa: F401
from followset.certificate import cached_certificate
from followset.mapspec import load_map
from trailer_env import reward_wrappers as rw
from trailer_env.reward_wrappers import FollowSetReward, inside_lookup


@pytest.fixture(scope="module")
def paper_cert():
    return cached_certificate(load_map("paper"), progress=False)


class ActionSpy(gym.Wrapper):
    """Records every action that reaches the env."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)


def _outside_and_inside_points(lookup, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-25, 25, size=(n, 2))
    flags = np.array([lookup(p) for p in pts])
    assert flags.any() and not flags.all()
    return pts[~flags], pts[flags]


def test_inside_lookup_is_the_shields_test(paper_cert):
    lookup = inside_lookup(paper_cert)
    # this cert only (its tail is not proved: the explicit opt-in)
    shield = gym.make("TankTrailer-v0", map="paper", shield={"proved_only": False}, certificate=paper_cert).env
    while not hasattr(shield, "in_follow_set"):
        shield = shield.env
    pts = np.random.default_rng(1).uniform(-32, 32, size=(3000, 2))
    assert [lookup(p) for p in pts] == [shield.in_follow_set(p) for p in pts]
    both = inside_lookup(paper_cert, paper_cert)                  # a union (a family's members): same set here
    assert [both(p) for p in pts] == [lookup(p) for p in pts]
    assert all(both.depth_at(p) == lookup.depth_at(p) for p in pts[:200])
    # and it agrees with the paving itself: a point the lookup calls inside lies in an INSIDE box
    inside_pts = pts[[lookup(p) for p in pts]]
    assert paper_cert.paving.contains(inside_pts).all()
    with pytest.raises(ValueError, match="'cert'"):
        inside_lookup("paper.cert")


def test_the_merged_lookup_is_the_union_of_the_rasters_pixel_rule():
    """InsideLookup merges rasters on one grid into one coverage raster: the answer must be the union of
    shield_kernels.depth_at's on every raster, on pixel edges, outside the grids and for non-finite points."""
    rng = np.random.default_rng(3)
    same = [(np.where(rng.random((40, 30)) < 0.4, 0, -1).astype(np.int16), -10.0, -5.0, 0.5, 0.25) for _ in range(3)]
    other = (np.where(rng.random((16, 16)) < 0.5, 2, -1).astype(np.int16), -3.0, -3.0, 0.375, 0.375)
    rasters = same + [other]
    lookup = rw.InsideLookup(rasters)
    assert len(lookup._covered) == 2
    pts = [*rng.uniform(-12, 12, size=(3000, 2))]
    pts += [(-10.0 + 0.5 * i, -5.0 + 0.25 * j) for i in range(-1, 42) for j in range(-1, 32)]    # pixel corners
    pts += [(np.nan, 0.0), (0.0, np.nan), (np.inf, 0.0), (-np.inf, 1.0), (1e300, 1e300), (9.999999999, 2.5)]
    for y in pts:
        want = any(rw.sk.depth_at(float(y[0]), float(y[1]), *r) >= 0 for r in rasters)
        assert lookup(y) == want, y


def test_adds_only_the_penalty_and_never_changes_the_action(paper_cert):
    penalty = 0.3
    spy = ActionSpy(gym.make("TankTrailer-v0", map="paper"))
    wrapped = FollowSetReward(spy, penalty=penalty, certificate=paper_cert)
    plain = gym.make("TankTrailer-v0", map="paper")
    rng = np.random.default_rng(0)
    terms = []
    for ep in range(3):
        o1, _ = wrapped.reset(seed=ep)
        o2, _ = plain.reset(seed=ep)
        done = False
        while not done:
            a = rng.uniform(-1, 1, size=2).astype(np.float32)
            o1, r1, te1, tr1, i1 = wrapped.step(a)
            o2, r2, te2, tr2, i2 = plain.step(a)
            np.testing.assert_array_equal(spy.actions[-1], a)               # the agent's action, as given
            np.testing.assert_array_equal(o1, o2)
            assert (te1, tr1) == (te2, tr2) and i1["cost"] == i2["cost"]
            term = i1["rewards"]["follow_set"]
            assert term in (0.0, -penalty)
            assert r1 == pytest.approx(r2 + term, abs=1e-12)
            assert {k: v for k, v in i1["rewards"].items() if k != "follow_set"} == i2["rewards"]
            assert "shield" not in i1 and "intervention" not in i1["rewards"]
            y = wrapped.unwrapped.flat_state[:2]
            assert (term == 0.0) == wrapped.in_follow_set(y)
            terms.append(term)
            done = te1 or tr1 or len(terms) > 400
    assert len(spy.actions) == len(terms)


def test_penalty_outside_the_inside_paving(paper_cert):
    """A start with y outside the INSIDE paving is penalized on its step, one deep inside is not."""
    lookup = inside_lookup(paper_cert)
    env = FollowSetReward(gym.make("TankTrailer-v0", map="paper"), penalty=0.05, certificate=paper_cert)
    outside, inside = _outside_and_inside_points(lookup)
    deep = [p for p in inside if lookup.depth_at(p) >= 6]
    ell = load_map("paper").robot.hitch
    seen = set()
    for y in [*outside[:40], *deep[:10]]:
        x = [y[0] + ell, y[1], 0.0, 0.0, 1.0]                    # heading 0: the tank is ell ahead of y
        try:
            env.reset(seed=0, options={"state": x})
        except ValueError:
            continue
        _, _, _, _, info = env.step(np.zeros(2, np.float32))
        y_end = env.unwrapped.flat_state[:2]
        assert info["rewards"]["follow_set"] == (0.0 if lookup(y_end) else -0.05)
        seen.add(info["rewards"]["follow_set"])
    assert seen == {0.0, -0.05}
    assert 0 < env.outside_rate < 1


def test_bad_arguments_and_the_trusted_path(paper_cert, monkeypatch):
    base = gym.make("TankTrailer-v0", map="paper")
    with pytest.raises(ValueError, match="'penalty'"):
        FollowSetReward(base, penalty=-1.0, certificate=paper_cert)
    with pytest.raises(ValueError, match="'certificate'"):
        FollowSetReward(base, certificate=42)
    with pytest.raises(ValueError, match="'env'"):
        FollowSetReward(gym.make("CartPole-v1"))
    calls = []
    real = rw.trusted_certificate

    def spy(source, spec, **kw):
        calls.append((source, spec.name, kw))
        return real(source, spec, **kw)

    monkeypatch.setattr(rw, "trusted_certificate", spy)
    FollowSetReward(base, certificate=paper_cert)
    FollowSetReward(base)                                      # None: the cache, through the same function
    assert [(c[0] is paper_cert, c[1]) for c in calls] == [(True, "paper"), (False, "paper")]
    assert calls[1][0] is None
