"""The random stage: Gaussian actions with the grasp reflex, the paper's autonomous interaction data.

Pure Gaussian actions almost never bring the fingertips down to the table, so (as visual foresight's
collection does) the vertical component is biased by the gripper's own state, which the robot knows
(no object positions are used, nothing scripts a grasp):
- fingers open: the hand drifts down toward the table (mean dz < 0), so the reflex gets its chances;
- fingers closed and low: it drifts up (mean dz > 0), lifting whatever the reflex caught; an empty hand
  reopens once high (the reflex's rule) and starts drifting down again.
Horizontal moves and yaw are zero-mean Gaussian, correlated over time (AR(1)) so the hand sweeps across
the table instead of jittering in place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gvf_data.env import Observation

CLOSED_OPENING = 0.075  # m: a pad gap below this means the reflex has closed (fully open is 0.09)


@dataclass(frozen=True)
class RandomPolicyConfig:
    """Parameters of the biased Gaussian random walk."""

    xy_std: float = 0.03
    """Standard deviation of dx and dy per step (m)."""
    yaw_std: float = 0.25
    """Standard deviation of dyaw per step (rad)."""
    z_std: float = 0.015
    """Standard deviation of dz per step (m)."""
    descend: float = 0.025
    """Mean downward step while the fingers are open (m)."""
    lift: float = 0.03
    """Mean upward step while the fingers are closed and the hand is below `carry_height` (m)."""
    carry_height: float = 0.08
    """Above this the closed hand wanders level, carrying what it holds (m)."""
    smoothing: float = 0.5
    """AR(1) coefficient of the horizontal and yaw noise (0 = white noise)."""

    def __post_init__(self):
        if min(self.xy_std, self.yaw_std, self.z_std) < 0 or self.descend < 0 or self.lift < 0:
            raise ValueError("standard deviations and drifts must be non-negative")
        if not 0 <= self.smoothing < 1:
            raise ValueError(f"smoothing {self.smoothing} must be in [0, 1)")


class RandomPolicy:
    """Draws one action per step from the biased random walk; `reset()` starts a new episode."""

    def __init__(self, config: RandomPolicyConfig, rng: np.random.Generator):
        self.config, self.rng = config, rng
        self._noise = np.zeros(3)

    def reset(self) -> None:
        self._noise = np.zeros(3)

    def act(self, obs: Observation) -> np.ndarray:
        cfg = self.config
        fresh = self.rng.normal(size=3) * [cfg.xy_std, cfg.xy_std, cfg.yaw_std]
        rho = cfg.smoothing
        self._noise = rho * self._noise + np.sqrt(1 - rho**2) * fresh
        z, opening = float(obs.state[2]), float(obs.state[4])
        closed = opening < CLOSED_OPENING
        mean_dz = (cfg.lift if z < cfg.carry_height else 0.0) if closed else -cfg.descend
        dz = mean_dz + self.rng.normal() * cfg.z_std
        dx, dy, dyaw = self._noise
        return np.array([dx, dy, dz, dyaw], dtype=np.float32)
