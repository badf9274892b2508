"""Standardisation of robot state and actions with dataset statistics, kept as buffers.

Both learned models run in normalised units; the statistics live in the weights (not in LeRobot's
processor files) so a checkpoint is self-contained.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from gvf_data.constants import ACTION_KEY, STATE_KEY


class Standardizer(nn.Module):
    """x -> (x - mean) / std for observation.state and action; `set` copies LeRobot-layout stats."""

    def __init__(self, state_dim: int, action_dim: int):
        super().__init__()
        self.register_buffer("state_mean", torch.zeros(state_dim))
        self.register_buffer("state_std", torch.ones(state_dim))
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))

    def set(self, stats: dict) -> None:
        """Copy mean/std of observation.state and action from {key: {"mean": .., "std": ..}}."""
        for key, prefix in ((STATE_KEY, "state"), (ACTION_KEY, "action")):
            getattr(self, f"{prefix}_mean").copy_(torch.as_tensor(stats[key]["mean"], dtype=torch.float32).reshape(-1))
            std = torch.as_tensor(stats[key]["std"], dtype=torch.float32).reshape(-1)
            getattr(self, f"{prefix}_std").copy_(std.clamp_min(1e-4))  # a constant dimension must not divide by 0

    def state(self, x: Tensor) -> Tensor:
        return (x - self.state_mean) / self.state_std

    def unstate(self, x: Tensor) -> Tensor:
        return x * self.state_std + self.state_mean

    def action(self, x: Tensor) -> Tensor:
        return (x - self.action_mean) / self.action_std

    def unaction(self, x: Tensor) -> Tensor:
        return x * self.action_std + self.action_mean
