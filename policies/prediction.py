"""What the planner asks of a predictor: one context type, one prediction type, one protocol.

Both the learned video predictor (policies/mpc.LearnedPredictor) and the sim oracle
(policies/oracle_predictor.SimOraclePredictor) implement `Predictor`, so the agent (policies/mpc.py) and
every tool that scores action sequences talk to either through the same three members, as TD-MPC2's
planner talks to its world model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gvf.policies.cem import pixel_cost


@dataclass
class PlanningContext:
    """The situation a prediction starts from (what the agent has seen so far)."""

    frames: np.ndarray
    """(C, H, W, 3) uint8: the last C frames, `action_repeat` control steps apart, ending now."""
    state: np.ndarray
    """(S,) the robot state at the first of them."""
    actions: np.ndarray
    """((C-1) k, A) the control actions taken between them."""
    designated: np.ndarray
    """(D, 2) the designated pixels now (camera coordinates)."""
    first_designated: np.ndarray
    """(D, 2) the same points in the first of the frames."""

    @classmethod
    def of_pixels(cls, designated: np.ndarray) -> PlanningContext:
        """Designated pixels alone, no history: all a predictor that reads the world itself (the sim oracle) needs."""
        d = np.asarray(designated, dtype=float).reshape(-1, 2)
        return cls(np.zeros((0, 0, 0, 3), np.uint8), np.zeros(0, np.float32), np.zeros((0, 0), np.float32), d, d)


def context_from_history(frames: list, states: list, actions: list, pixels: list, action_repeat: int, context_frames: int,
                         action_dim: int) -> PlanningContext:
    """The context now from an episode's history (one entry per step: frames/states/pixels up to now, actions before it):
    the last `context_frames` frames `action_repeat` steps apart (the first frame repeated before the episode had that
    many), the actions between them (zeros before the episode) and the designated pixels now and at the first."""
    k, c, now = action_repeat, context_frames, len(frames) - 1
    index = [max(now - k * (c - 1 - i), 0) for i in range(c)]
    first = now - k * (c - 1)  # may be negative: no action was taken before the episode
    acts = np.array([actions[j] if j >= 0 else np.zeros(action_dim, np.float32) for j in range(first, now)], np.float32)
    return PlanningContext(np.stack([frames[i] for i in index]), states[index[0]], acts.reshape(-1, action_dim), pixels[-1], pixels[index[0]])


@dataclass
class Prediction:
    """What a predictor returns for M sequences of T actions and D designated pixels."""

    images: np.ndarray | None
    """(M, T', H, W, 3) uint8 predicted frames (T' = T / action_repeat), or None where they were not asked for."""
    pixel_maps: np.ndarray | None
    """(M, T', D, H, W) float32: where each designated pixel is (each map sums to 1); None where `points` are exact."""
    states: np.ndarray
    """(M, T', S) float32: the robot state."""
    points: np.ndarray | None = None
    """(M, T', D, 2) exact positions of the designated points (the oracle's), not clipped to the image."""

    def cost(self, goals: np.ndarray) -> np.ndarray:
        """Equation 9 (M,): summed over steps and designated pixels, the expected distance (px) to the goal pixels (D, 2).

        From exact points where the predictor has them: a one-hot map clipped to the image border would
        reward pushing a piece out of the picture towards a goal near the edge."""
        if self.points is not None:
            return np.linalg.norm(self.points - np.asarray(goals)[None, None], axis=-1).sum(axis=(1, 2))
        return pixel_cost(self.pixel_maps, goals)


class Predictor(Protocol):
    """Anything the planner can rank action sequences with."""

    action_repeat: int
    """Control steps per predicted frame (sequence lengths must be multiples of it)."""
    context_frames: int
    """Frames of history `set_context` wants."""

    def set_context(self, context: PlanningContext) -> None:
        """Where the next predictions start."""

    def predict(self, actions: np.ndarray, images: bool = True) -> Prediction:
        """(M, T, A) action sequences -> their predicted futures (images only when asked: they may cost extra)."""
