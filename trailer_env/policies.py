"""Reference policies for TankTrailer-v0: uniform random, adversarial (for shield campaigns and baselines) and a
scripted goal seeker (what a safe agent does: the shield's permissiveness, issue #13).

Both act on the env's normalized action (``flat`` mode: a0 ∝ trailer jerk, a1 ∝
trailer angular acceleration) and are deterministic given their seed.

:class:`AdversarialPolicy` tries to break the constraints the way a bad agent
would, alternating two attacks every ``phase_steps`` control periods:

* *ram*: full forward jerk and a proportional turn of the trailer heading toward
  the nearest obstacle point (vertices and edge points of the map's obstacles,
  densified every 0.5 m), so the robot drives into it at top speed;
* *jackknife*: the speed floor (a0 = −1) and full trailer angular acceleration in
  one direction (a1 = ±1): at trailer turn rate z6 and tank speed x5 the hitch
  angle satisfies sin δ = ℓ·z6/x5, so slow and sharp turns push |δ| past the bound.
"""

from __future__ import annotations

import math

import numpy as np

from followset.mapspec import MapSpec, load_map

__all__ = ["RandomPolicy", "AdversarialPolicy", "GoalSeekerPolicy", "goal_seeking_action", "obstacle_points"]


def obstacle_points(spec: MapSpec, spacing: float = 0.5) -> np.ndarray:
    """(K, 2) points on the obstacles' boundaries, at most ``spacing`` [m] apart."""
    pts = []
    for poly in spec.obstacles:
        p = np.asarray(poly, dtype=float)
        q = np.roll(p, -1, axis=0)
        for a, b in zip(p, q):
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
            t = np.arange(n)[:, None] / n
            pts.append(a + t * (b - a))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


class RandomPolicy:
    """Uniform actions in [-1, 1]²."""

    def __init__(self, seed: int | None = None):
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def __call__(self, env) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


class AdversarialPolicy:
    """Steers toward the nearest obstacle and toward the hitch limit (see the module docstring).

    Parameters
    ----------
    map : the env's map (name, path, dict or MapSpec)
    phase_steps : control periods per attack before switching (default 40 = 4 s)
    gain : proportional turn gain of the ram attack [1/rad]
    seed : draws the first attack and the jackknife direction of each episode
    """

    def __init__(self, map="paper", phase_steps: int = 40, gain: float = 3.0, seed: int | None = None):
        if isinstance(phase_steps, bool) or not isinstance(phase_steps, int) or phase_steps < 1:
            raise ValueError(f"AdversarialPolicy: parameter 'phase_steps' must be an int >= 1, got {phase_steps!r}")
        if not (math.isfinite(gain) and gain > 0):
            raise ValueError(f"AdversarialPolicy: parameter 'gain' must be a finite number > 0, got {gain!r}")
        self.spec = load_map(map)
        self.points = obstacle_points(self.spec)
        self.phase_steps = int(phase_steps)
        self.gain = float(gain)
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.offset = int(self.rng.integers(2)) * self.phase_steps
        self.turn = float(self.rng.choice([-1.0, 1.0]))

    def __call__(self, env) -> np.ndarray:
        base = env.unwrapped
        x = base.state
        y = base.trailer_position
        phase = ((self.t + self.offset) // self.phase_steps) % 2
        self.t += 1
        if phase == 0 and len(self.points):
            d = self.points - y
            target = d[np.argmin(np.einsum("ij,ij->i", d, d))]
            err = math.atan2(target[1], target[0]) - x[3]
            err = (err + math.pi) % (2 * math.pi) - math.pi
            return np.array([1.0, np.clip(self.gain * err, -1.0, 1.0)], dtype=np.float32)
        return np.array([-1.0, self.turn], dtype=np.float32)


def goal_seeking_action(obs: np.ndarray, mode: str, limits) -> np.ndarray:
    """Actions (n, 2) of the scripted goal seeker from observations (n, >= 7), vectorized.

    ``velocity`` mode: commanded speed at mid-range, direction toward the goal (bearing / max offset).
    ``flat`` mode: PD on the trailer speed (to 1.75 m/s, obs 0 and 1) and on the turn rate (obs 2) toward
    0.6 × the goal bearing (clipped to ±0.5 rad/s); the bearing is atan2(goal_left, goal_forward) (obs 6, 5).
    """
    obs = np.atleast_2d(np.asarray(obs, dtype=float))
    n = obs.shape[0]
    bearing = np.arctan2(obs[:, 6], obs[:, 5])                 # goal direction in the trailer frame
    if mode == "velocity":
        return np.stack([np.zeros(n), np.clip(bearing / limits.max_heading_offset, -1, 1)], axis=1)
    z3, z4, z6 = obs[:, 0], obs[:, 1], obs[:, 2]
    a1 = np.clip((1.0 * (1.75 - z3) - 2.0 * z4) / limits.max_jerk, -1, 1)
    a2 = np.clip(2.0 * (np.clip(0.6 * bearing, -0.5, 0.5) - z6) / limits.max_turn_accel, -1, 1)
    return np.stack([a1, a2], axis=1)


class GoalSeekerPolicy:
    """Steers the trailer toward the episode's goal (:func:`goal_seeking_action` on the env's last observation).

    Deterministic; ``seed`` is accepted for the common interface. Needs an env whose observation starts with
    the flat-state and goal entries of TankTrailer-v0's table (indices 0-6)."""

    def __init__(self, seed: int | None = None):
        self.obs = None

    def reset(self, seed: int | None = None) -> None:
        self.obs = None

    def __call__(self, env) -> np.ndarray:
        base = env.unwrapped
        obs = base.observation()
        return goal_seeking_action(obs, base.action_mode, base.limits)[0].astype(np.float32)
