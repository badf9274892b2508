"""Pinhole projection of the `front` camera: world points <-> pixels (the paper's goal interface).

Pixels are continuous (u, v) = (column, row) with the centre of the top-left pixel at (0.5, 0.5), so
`int(u), int(v)` indexes the image. Camera parameters come from the compiled model (camera position,
orientation and fovy), so projections agree with what MuJoCo renders.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class Camera:
    """A fixed camera: position (3,), rotation (3, 3) whose columns are the camera axes, image size."""

    pos: np.ndarray
    rot: np.ndarray
    fovy: float
    height: int
    width: int

    @classmethod
    def for_scene(cls, height: int, width: int) -> "Camera":
        """The scene's fixed camera at this image size, from an empty scene (its pose does not depend on objects)."""
        from gvf_data.scene import Layout, SceneConfig, build_model

        model = build_model(SceneConfig(height=height, width=width), Layout((), hand_start=(0.0, 0.0, 0.1, 0.0)))
        return cls.from_model(model, height, width)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, height: int, width: int, name: str = "front") -> "Camera":
        cam = model.camera(name)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)  # a fixed camera's pose does not depend on qpos
        return cls(data.cam_xpos[cam.id].copy(), data.cam_xmat[cam.id].reshape(3, 3).copy(), float(model.cam_fovy[cam.id]), height, width)

    @property
    def focal(self) -> float:
        return 0.5 * self.height / np.tan(np.radians(self.fovy) / 2)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) pixels (u = column, v = row)."""
        p = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.pos) @ self.rot  # camera frame, looks along -z
        depth = -p[:, 2]
        u = self.width / 2 + self.focal * p[:, 0] / depth
        v = self.height / 2 - self.focal * p[:, 1] / depth
        return np.stack([u, v], axis=1)

    def unproject(self, pixels: np.ndarray, plane_z: float = 0.0) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) points where their rays meet the horizontal plane z = plane_z."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        ray_cam = np.stack([(uv[:, 0] - self.width / 2) / self.focal, -(uv[:, 1] - self.height / 2) / self.focal,
                            -np.ones(len(uv))], axis=1)
        ray = ray_cam @ self.rot.T
        t = (plane_z - self.pos[2]) / ray[:, 2]
        return self.pos + t[:, None] * ray

    def inside(self, pixels: np.ndarray) -> np.ndarray:
        uv = np.asarray(pixels).reshape(-1, 2)
        return (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
