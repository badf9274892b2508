"""The sim-oracle predictor (beyond the paper): 'predicts' by rolling actions out in a copy of the scene.

Same role as the learned video predictor: given the current situation, M action sequences and the
designated pixels, return the future frames and, per designated pixel, a map over image locations. Here
each sequence is played in a private TabletopEnv restored exactly (mj_setState) to the real env's
snapshot, and the maps are one-hot at the true projection of the designated object points. It is the
upper bound that separates planning failures from prediction failures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gvf_data.camera import Camera
from gvf_data.env import TabletopEnv


@dataclass
class Prediction:
    """What a predictor returns for M sequences of T actions and D designated pixels."""

    images: np.ndarray
    """(M, T, H, W, 3) uint8: the frame after each action."""
    pixel_maps: np.ndarray
    """(M, T, D, H, W) float32: where each designated pixel is after each action (each map sums to 1)."""
    states: np.ndarray
    """(M, T, 5) float32: the robot state after each action."""


class SimOraclePredictor:
    """Predictions from the simulator itself; `set_context` takes the real env's current situation."""

    def __init__(self, env: TabletopEnv):
        self.real = env
        self.sim = TabletopEnv(env.config)
        self.sim.reset(env.layout, env.allowed_region)
        self.camera = Camera.from_model(self.sim.model, env.config.scene.height, env.config.scene.width)

    def set_context(self, designated_pixels: np.ndarray) -> None:
        """Snapshot the real env; attach each designated pixel (D, 2) to the object point under it."""
        self.snap = self.real.snapshot()
        self.sim.restore(self.snap)
        bodies = self.sim._obj_bodies
        centres = self.sim.object_centres()  # (n, 3) object centres in the world
        seen = self.camera.project(centres)
        self.tracked = []
        for pix in np.asarray(designated_pixels, dtype=float).reshape(-1, 2):
            k = int(np.argmin(np.linalg.norm(seen - pix, axis=1)))  # the object under (nearest to) the pixel
            body = bodies[k]
            local = self.sim.data.xmat[body].reshape(3, 3).T @ (centres[k] - self.sim.data.xpos[body])
            self.tracked.append((body, local))

    def predict(self, actions: np.ndarray) -> Prediction:
        """Roll out (M, T, 4) action sequences from the context; the real env is left untouched."""
        m, t, _ = actions.shape
        h, w = self.real.config.scene.height, self.real.config.scene.width
        images = np.zeros((m, t, h, w, 3), np.uint8)
        maps = np.zeros((m, t, len(self.tracked), h, w), np.float32)
        states = np.zeros((m, t, 5), np.float32)
        for i in range(m):
            self.sim.restore(self.snap)
            for j in range(t):
                obs = self.sim.step(actions[i, j])
                images[i, j], states[i, j] = obs.image, obs.state
                for d, (body, local) in enumerate(self.tracked):
                    point = self.sim.data.xpos[body] + self.sim.data.xmat[body].reshape(3, 3) @ local
                    u, v = self.camera.project(point[None])[0]
                    maps[i, j, d, int(np.clip(v, 0, h - 1)), int(np.clip(u, 0, w - 1))] = 1.0
        return Prediction(images, maps, states)

    def close(self) -> None:
        self.sim.close()
