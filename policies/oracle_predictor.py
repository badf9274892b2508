"""The sim-oracle predictor (beyond the paper): 'predicts' by rolling actions out in copies of the scene.

Same role as the learned video predictor (policies/prediction.Predictor): given the current situation and
M action sequences, return where the designated pixels go. Each sequence is played in a private
TabletopEnv restored exactly (mj_setState) to the real env's snapshot; the designated points are the
object points under the designated pixels, followed exactly (`Prediction.points`, not clipped to the
image) and, when images are asked for, rendered with their one-hot maps. It is the upper bound that
separates planning failures from prediction failures.

Speed: the M rollouts are split over `workers` threads, one simulator each, built once per scene (MuJoCo
releases the GIL inside mj_step); a cost-only call renders nothing. A call that asks for images runs on the
calling thread (the renderers' EGL contexts are bound to it).

A coarser physics step for the rollouts (`timestep`, `gvf eval --oracle-timestep`; beyond the paper) makes a
replan cheaper, at the price of predictions that are no longer the world's own. At 0.004 s (the world steps
0.002 s) the rollouts take 0.58 of the time and rank most replans' samples nearly as the exact ones do (median
Spearman 0.98), but not those of the hooks and some novel tools (0.3-0.6), and the planner solves fewer runs with
them; from 0.008 s on the ranking is near chance (Spearman 0.2; docs/experiments/oracle_cost.md).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np

from gvf_data.camera import Camera
from gvf_data.constants import STATE_NAMES
from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.scene import TIMESTEP_RANGE
from gvf.policies.prediction import PlanningContext, Prediction


THREADS: int | None = None
"""Rollout threads of every oracle this process makes (None: one per core, at most 8); an evaluation spread over N
worker processes gives each cores // N, so the workers do not fight over the cores."""


def default_workers() -> int:
    return THREADS or max(1, min(8, os.cpu_count() or 1))


def rollout_config(config: EnvConfig, timestep: float) -> EnvConfig:
    """The world's config with the rollouts' physics step (s): the control step in whole physics steps, no finer than
    the world's and no coarser than the scene allows (its steps are whole too: 0.2 s / 0.004 s = 50)."""
    control, world = 1.0 / config.control_hz, config.scene.timestep
    coarsest = TIMESTEP_RANGE[1]
    n = control / timestep
    if not (world - 1e-12 <= timestep <= coarsest + 1e-12 and abs(n - round(n)) < 1e-6):
        raise ValueError(f"--oracle-timestep {timestep:g} s must split the {control:g} s control step into whole physics steps, "
                         f"from the world's own {world:g} s to {coarsest:g} s (e.g. {2 * world:g}: {round(control / (2 * world))} "
                         f"steps a control step, where the world takes {round(control / world)})")
    return replace(config, scene=replace(config.scene, timestep=control / round(n)))


class SimOraclePredictor:
    """Predictions from the simulator itself; `set_context` snapshots the real env's current situation."""

    action_repeat = 1
    context_frames = 1

    def __init__(self, env: TabletopEnv, workers: int | None = None, timestep: float | None = None):
        self.real = env
        config = env.config if timestep is None else rollout_config(env.config, timestep)
        self.sims = []
        for _ in range(workers or default_workers()):
            sim = TabletopEnv(config)  # the same bodies, so the real env's snapshot restores into it
            sim.reset(env.layout, env.allowed_region)
            self.sims.append(sim)
        self.camera = Camera.from_model(self.sims[0].model, env.config.scene.height, env.config.scene.width)
        self.pool = ThreadPoolExecutor(len(self.sims)) if len(self.sims) > 1 else None

    def set_context(self, context: PlanningContext) -> None:
        """Snapshot the real env; attach each designated pixel (D, 2) to the object point under it (the frames are
        not needed: the simulator is the world itself)."""
        designated = context.designated
        self.snap = self.real.snapshot()
        sim = self.sims[0]
        sim.restore(self.snap)
        centres = sim.object_centres()  # (n, 3) object centres in the world
        seen = self.camera.project(centres)
        self.tracked = []
        for pix in np.asarray(designated, dtype=float).reshape(-1, 2):
            k = int(np.argmin(np.linalg.norm(seen - pix, axis=1)))  # the object under (nearest to) the pixel
            pos, rot, _ = sim.body_pose(k)
            self.tracked.append((k, rot.T @ (centres[k] - pos)))  # the point in the object's frame

    def _points(self, sim: TabletopEnv) -> np.ndarray:
        """(D, 3) world positions of the tracked points now."""
        out = []
        for k, local in self.tracked:
            pos, rot, _ = sim.body_pose(k)
            out.append(pos + rot @ local)
        return np.array(out).reshape(-1, 3)

    def _rollout(self, sim: TabletopEnv, seqs: np.ndarray, images: bool):
        m, t, _ = seqs.shape
        h, w = self.real.config.scene.height, self.real.config.scene.width
        frames = np.zeros((m, t, h, w, 3), np.uint8) if images else None
        points = np.zeros((m, t, len(self.tracked), 3))
        states = np.zeros((m, t, len(STATE_NAMES)), np.float32)
        for i in range(m):
            sim.restore(self.snap)
            for j in range(t):
                sim.advance(seqs[i, j])
                points[i, j], states[i, j] = self._points(sim), sim.robot_state()
                if images:
                    frames[i, j] = sim.render()
        return frames, points, states

    def predict(self, actions: np.ndarray, images: bool = True) -> Prediction:
        """Roll out (M, T, 4) action sequences from the context; the real env is left untouched."""
        actions = np.asarray(actions)
        m, t, _ = actions.shape
        chunks = [c for c in np.array_split(np.arange(m), len(self.sims)) if len(c)]
        jobs = [(sim, actions[c], images) for sim, c in zip(self.sims, chunks)]
        # threads only without rendering: an EGL context belongs to the thread that made it current
        threaded = self.pool is not None and len(jobs) > 1 and not images
        parts = list(self.pool.map(lambda job: self._rollout(*job), jobs)) if threaded else [self._rollout(*job) for job in jobs]
        points = np.concatenate([p[1] for p in parts])  # (M, T, D, 3)
        pix = self.camera.project(points.reshape(-1, 3)).reshape(m, t, -1, 2)
        maps = None
        if images:  # one-hot maps at the true projections, clipped to the image (what the viewer shows)
            h, w = self.real.config.scene.height, self.real.config.scene.width
            maps = np.zeros((m, t, pix.shape[2], h, w), np.float32)
            v, u = np.clip(pix[..., 1].astype(int), 0, h - 1), np.clip(pix[..., 0].astype(int), 0, w - 1)
            mi, ti, di = np.indices(pix.shape[:3])
            maps[mi, ti, di, v, u] = 1.0
        return Prediction(np.concatenate([p[0] for p in parts]) if images else None, maps,
                          np.concatenate([p[2] for p in parts]), pix)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
        for sim in self.sims:
            sim.close()
