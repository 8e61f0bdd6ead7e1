"""Named reward terms and safety-cost channels (pure numpy, batched).

reward = Σ terms, with (weights from :class:`~trailer_env.config.RewardConfig`)

* ``progress`` = w_p · (d_prev − γ·d_new)       potential-based shaping, Φ = −d, d = trailer-to-goal distance [m]
* ``success``  = w_s  on the step the trailer centre enters the goal disc
* ``collision`` = −w_c on a step with any violation (collision, hitch, workspace)
* ``effort``   = −w_e · |a|², a the normalized action in [-1, 1]²

Cost (Safety-Gymnasium convention): ``cost`` = 1.0 on a step with a violation,
with channels ``collision`` (robot overlaps an obstacle), ``hitch``
(|x3 − x4| > the map's hitch bound), ``workspace`` (robot leaves the workspace).
"""

from __future__ import annotations

import numba
import numpy as np

from .config import RewardConfig

__all__ = ["REWARD_TERMS", "COST_CHANNELS", "reward_terms", "costs", "reward_row", "reward_weights"]

REWARD_TERMS = ("progress", "success", "collision", "effort")
COST_CHANNELS = ("collision", "hitch", "workspace")


def costs(collision, hitch, workspace) -> dict:
    """Per-channel costs (float, 1.0 = violated) and the total ``cost`` = max of the channels.

    Arguments: bool arrays (batched) or Python bools (one env; then the costs are floats).
    """
    return {"collision": 1.0 * collision, "hitch": 1.0 * hitch, "workspace": 1.0 * workspace,
            "cost": 1.0 * (collision | hitch | workspace)}


def reward_weights(cfg: RewardConfig) -> np.ndarray:
    """(progress, progress_gamma, success, collision, effort) as float64, for :func:`reward_row`."""
    return np.array([cfg.progress, cfg.progress_gamma, cfg.success, cfg.collision, cfg.effort], dtype=float)


@numba.njit(cache=True, nogil=True)
def reward_row(w, d_prev, d_new, success, violation, action_sq):
    """The terms (progress, success, collision, effort) for one env; w = :func:`reward_weights`.

    The one implementation of the reward: :func:`reward_terms`, the single env and the
    native vector env's compiled step call it.
    """
    return (w[0] * (d_prev - w[1] * d_new), w[2] if success else 0.0, -w[3] if violation else 0.0,
            -w[4] * action_sq)


@numba.njit(cache=True, nogil=True)
def _reward_kernel(w, d_prev, d_new, success, violation, action_sq, out):
    for i in range(d_prev.shape[0]):
        out[0, i], out[1, i], out[2, i], out[3, i] = reward_row(w, d_prev[i], d_new[i], success[i], violation[i],
                                                                action_sq[i])


def reward_terms(cfg: RewardConfig, d_prev, d_new, success, violation, action, *, action_sq=None) -> dict:
    """Weighted terms (each (N,), or floats for scalar arguments) keyed by :data:`REWARD_TERMS`.

    ``action_sq``: |a|² if already computed (then ``action`` is not used). (:func:`reward_row` per env.)
    """
    sq = np.sum(np.square(action), axis=-1) if action_sq is None else action_sq
    args = np.broadcast_arrays(np.asarray(d_prev, dtype=float), np.asarray(d_new, dtype=float),
                               np.asarray(success, dtype=bool), np.asarray(violation, dtype=bool),
                               np.asarray(sq, dtype=float))
    lead = args[0].shape
    flat = [np.ascontiguousarray(a.reshape(-1)).copy() for a in args]
    out = np.empty((4, flat[0].shape[0]))
    _reward_kernel(reward_weights(cfg), *flat, out)
    if lead == ():
        return {k: float(out[j, 0]) for j, k in enumerate(REWARD_TERMS)}
    return {k: out[j].reshape(lead) for j, k in enumerate(REWARD_TERMS)}
