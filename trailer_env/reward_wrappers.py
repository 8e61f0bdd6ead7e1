"""Reward wrappers of TankTrailer-v0 that use the map's certificate without shielding.

```python
env = FollowSetReward(gym.make("TankTrailer-v0", map="harbor"), penalty=0.05)
obs, reward, terminated, truncated, info = env.step(action)   # the agent's action, never replaced
info["rewards"]["follow_set"]     # 0.0, or -penalty when the step ended with y outside the INSIDE paving
```

:class:`FollowSetReward` adds only the ``follow_set`` reward term of the shield
(:class:`trailer_env.shield.FollowSetShield`): −``penalty`` on a step that ends with the trailer centre y
outside the certificate's INSIDE paving (the boxes proven safe for the backup field), 0 otherwise. It never
looks at, changes or delays the action, adds no ``info["shield"]`` and no ``intervention`` term: it is the
"does the follow-set reward help on its own" baseline of the safe-RL benchmark (``training.benchmark``).

The certificate comes through the shield's one trusted path, :func:`followset.trust.trusted_certificate`
(verified from scratch on first use, then by the local trust record; an object is checked and copied), and
the point test is :func:`inside_lookup`: the raster of :func:`followset.raster.depth_raster` over the
INSIDE boxes, queried with :func:`trailer_env.shield_kernels.depth_at` — the same test as
``FollowSetShield.in_follow_set`` (a pixel wholly covered by INSIDE boxes counts as inside; boxes that do
not sit on the raster are left out, which only makes "inside" rarer).

Maps with a backup family: this wrapper uses the map's own certificate (member 0) only; a shield holding the
whole family tests the union of the members' INSIDE pavings (``inside_lookup(*member_certificates)``).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from followset.certificate import Certificate
from followset.raster import depth_raster
from followset.trust import trusted_certificate

from . import shield_kernels as sk
from .env import TankTrailerEnv

__all__ = ["InsideLookup", "inside_lookup", "FollowSetReward", "DEFAULT_FOLLOW_SET_PENALTY"]

logger = logging.getLogger(__name__)

#: the shield's default weight of the term (``ShieldConfig.follow_set_penalty``)
DEFAULT_FOLLOW_SET_PENALTY = 0.05


class InsideLookup:
    """Point test "y lies in the INSIDE paving" of one certificate or of the union of several, O(1) per raster.

    ``rasters``: one ``(depth, x0, y0, gx, gy)`` per certificate, as returned by
    :func:`followset.raster.depth_raster` (``depth`` (n₀, n₁) int16 Chebyshev depth, −1 where the pixel is
    not covered; raster origin ``x0``, ``y0`` and pixel sides ``gx``, ``gy`` [m]).
    """

    def __init__(self, rasters):
        self.rasters = [(np.ascontiguousarray(d, dtype=np.int16), float(x0), float(y0), float(gx), float(gy))
                        for d, x0, y0, gx, gy in rasters]
        if not self.rasters:
            raise ValueError("InsideLookup: parameter 'rasters' must hold at least one raster, got none")
        # the point test, once per step of a shielded env: rasters on one grid (a family's members share the map's
        # box and precision) merged into one coverage raster (0 covered, -1 not), one kernel call per grid
        grids: dict = {}
        for d, x0, y0, gx, gy in self.rasters:
            key = (x0, y0, gx, gy, d.shape)
            grids[key] = grids[key] | (d >= 0) if key in grids else d >= 0
        self._covered = [(np.where(m, 0, -1).astype(np.int16), x0, y0, gx, gy)
                         for (x0, y0, gx, gy, _), m in grids.items()]
        self._entry = None

    @property
    def single_grid(self):
        """(coverage, x0, y0, gx, gy) when every raster lies on one grid (a map's family: the union as one int16
        raster, 0 covered, −1 not), else None. What the shield's decision kernel reads."""
        return self._covered[0] if len(self._covered) == 1 else None

    def depth_at(self, y) -> int:
        """Pixels of clearance of y (2,) inside the paving (the largest over the union); −1 outside it."""
        y1, y2 = float(y[0]), float(y[1])
        return max(int(sk.depth_at(y1, y2, *r)) for r in self.rasters)

    def __call__(self, y) -> bool:
        """True when y (2,) [m] lies in a raster pixel covered by the INSIDE paving (of some certificate)."""
        if type(y) is np.ndarray and y.dtype == np.float64:
            y1, y2 = y[:2].tolist()                    # Python floats without numpy's scalar boxing
        else:
            y1, y2 = float(y[0]), float(y[1])
        if len(self._covered) == 1:                    # one grid (a map's family): one call, no generator
            entry = self._entry
            if entry is None:                          # depth_at compiled for these argument types (no dispatch)
                entry = self._entry = sk.compiled_entry(sk.depth_at, 0.0, 0.0, *self._covered[0])
            return entry(y1, y2, *self._covered[0]) >= 0
        return any(sk.depth_at(y1, y2, *r) >= 0 for r in self._covered)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_entry"] = None                         # compiled code: made again on first use
        return state


def inside_lookup(cert: Certificate, *more: Certificate) -> InsideLookup:
    """The INSIDE-paving point test of (trusted) certificates: what ``FollowSetShield.in_follow_set`` tests.

    One certificate: its INSIDE paving. Several (e.g. the members of a map's backup family): the union of
    their INSIDE pavings, as the shield's ``follow_set`` term uses them.

    :param cert: a certificate obtained through :func:`followset.trust.trusted_certificate` (or
        :func:`followset.certificate.cached_certificate`); this function does not verify it.
    :param more: further certificates of the same map.
    """
    rasters = []
    for i, c in enumerate((cert, *more)):
        if not isinstance(c, Certificate):
            raise ValueError(f"inside_lookup: parameter 'cert' (certificate {i}) must be a "
                             f"followset.certificate.Certificate, got {type(c).__name__}")
        rasters.append(depth_raster(c.paving.inside, np.asarray(c.paving.box, dtype=float)))
    return InsideLookup(rasters)


class FollowSetReward(gym.Wrapper):
    """Add the ``follow_set`` reward term (−``penalty`` while y is outside the INSIDE paving), no shield.

    :param env: a ``TankTrailerEnv`` or a wrapper of one (e.g. ``gym.make("TankTrailer-v0")``).
    :param penalty: weight of the term, a finite number >= 0 (default 0.05, the shield's default).
    :param certificate: the map's certificate or its path; None takes it from the cache (built with a
        progress bar when missing). Whatever the source it goes through
        :func:`followset.trust.trusted_certificate`, exactly as the shield's.
    :param cache_dir: certificate cache and trust store (default ``$FOLLOWSET_CACHE`` or ``~/.cache/followset``).
    :param eps: SIVIA precision of a certificate built for the cache [m] (the shield's default 0.1).
    :param cell_size: viable-set cell size of that certificate [m] (the shield's default 0.5).
    """

    def __init__(self, env: gym.Env, penalty: float = DEFAULT_FOLLOW_SET_PENALTY,
                 certificate: Certificate | str | Path | None = None, cache_dir: str | Path | None = None,
                 eps: float = 0.1, cell_size: float = 0.5):
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, TankTrailerEnv):
            raise ValueError(f"FollowSetReward: parameter 'env' must be a TankTrailerEnv (or wrap one), "
                             f"got {type(base).__name__}")
        if isinstance(penalty, bool) or not isinstance(penalty, (int, float)) or not math.isfinite(penalty) \
                or penalty < 0:
            raise ValueError(f"FollowSetReward: parameter 'penalty' must be a finite number >= 0, got {penalty!r}")
        if certificate is not None and not isinstance(certificate, (Certificate, str, Path)):
            raise ValueError(f"FollowSetReward: parameter 'certificate' must be a Certificate, a path or None, "
                             f"got {type(certificate).__name__}")
        self.penalty = float(penalty)
        self._base = base
        self.certificate = trusted_certificate(certificate, base.map_spec, cache_dir=cache_dir, eps=eps,
                                               cell_size=cell_size)
        self.inside = inside_lookup(self.certificate)
        self._n_steps = 0
        self._n_outside = 0

    def in_follow_set(self, y) -> bool:
        """y (2,) [m] in the certificate's INSIDE paving (the term's test)."""
        return self.inside(y)

    @property
    def outside_rate(self) -> float:
        """Share of the steps since the wrapper was made that ended with y outside the INSIDE paving."""
        return self._n_outside / max(self._n_steps, 1)

    def step(self, action) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)     # the action, untouched
        y = self._base.flat_state                                             # z1, z2 = the trailer centre
        inside = self.inside(y)
        term = 0.0 if inside else -self.penalty
        self._n_steps += 1
        self._n_outside += not inside
        info = dict(info)
        info["rewards"] = {**info.get("rewards", {}), "follow_set": term}
        return obs, float(reward) + term, terminated, truncated, info
