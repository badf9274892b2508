"""`gvf tasks show`: the first frame of a task with its designated points and goal arrows drawn on it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from gvf_data.camera import Camera
from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.tasks import TaskInstance, task_pixels

COLOURS = [(255, 230, 0), (0, 220, 255), (255, 80, 255), (120, 255, 120)]


def render_task(task: TaskInstance, scale: int = 8, base: EnvConfig | None = None) -> np.ndarray:
    """RGB image (scale x the camera's size) of the first frame with designated points and goal arrows."""
    base = base or EnvConfig()
    big = replace(base, scene=replace(base.scene, height=base.scene.height * scale, width=base.scene.width * scale))
    env = TabletopEnv(big)
    try:
        obs = env.reset(task.layout, task.allowed_region)
        camera = Camera.from_model(env.model, big.scene.height, big.scene.width)
        image = np.ascontiguousarray(obs.image)
        if task.allowed_region is not None:  # shade where the hand may not go
            x0, x1, y0, y1 = task.allowed_region
            far = camera.project(np.array([[x0, y1, 0], [x1, y1, 0], [x1, 0.32, 0], [x0, 0.32, 0]]))
            overlay = image.copy()
            cv2.fillPoly(overlay, [far.round().astype(np.int32)], (200, 40, 40))
            image = cv2.addWeighted(overlay, 0.3, image, 0.7, 0)
        start, goal = task_pixels(task, camera)
        for k, (a, b) in enumerate(zip(start, goal)):
            colour = COLOURS[k % len(COLOURS)]
            a, b = tuple(int(v) for v in a.round()), tuple(int(v) for v in b.round())
            cv2.circle(image, a, max(3, scale), colour, 2, cv2.LINE_AA)
            cv2.arrowedLine(image, a, b, colour, 2, cv2.LINE_AA, tipLength=0.2)
        return image
    finally:
        env.close()


def save_task_image(task: TaskInstance, path: Path, scale: int = 8) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(render_task(task, scale), cv2.COLOR_RGB2BGR)):
        raise ValueError(f"could not write {path}; use a .png or .jpg file name")
    return path
