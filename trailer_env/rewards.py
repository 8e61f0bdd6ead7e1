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

import numpy as np

from .config import RewardConfig

__all__ = ["REWARD_TERMS", "COST_CHANNELS", "reward_terms", "costs"]

REWARD_TERMS = ("progress", "success", "collision", "effort")
COST_CHANNELS = ("collision", "hitch", "workspace")


def costs(collision: np.ndarray, hitch: np.ndarray, workspace: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel costs (float, 1.0 = violated) and the total ``cost`` = max of the channels."""
    c = {"collision": collision.astype(float), "hitch": hitch.astype(float),
         "workspace": workspace.astype(float)}
    c["cost"] = np.maximum(np.maximum(c["collision"], c["hitch"]), c["workspace"])
    return c


def reward_terms(cfg: RewardConfig, d_prev: np.ndarray, d_new: np.ndarray, success: np.ndarray,
                 violation: np.ndarray, action: np.ndarray) -> dict[str, np.ndarray]:
    """Weighted terms (each (N,)) keyed by :data:`REWARD_TERMS`."""
    return {
        "progress": cfg.progress * (d_prev - cfg.progress_gamma * d_new),
        "success": np.where(success, cfg.success, 0.0),
        "collision": np.where(violation, -cfg.collision, 0.0),
        "effort": -cfg.effort * np.sum(np.square(action), axis=-1),
    }
