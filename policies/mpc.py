"""Visual MPC (paper, Algorithm 1): replan with CEM over a predictor's futures, execute, replan.

Every `replan_every` control steps the agent
  1. finds the designated pixels: the current image positions of the designated objects (as the
     visual_foresight simulation benchmark does, from the simulator; the goal pixels come from the task),
  2. gives the predictor its context (the last frames and actions, or the simulator's state),
  3. runs CEM (policies/cem.py): iteration 0 from the proposal model given the current image and state
     (guided) or from a Gaussian (plain visual MPC), ranked by the pixel-distance cost of equation 9,
  4. executes the first `replan_every` actions of the best sequence; the rest, shifted, warm-starts
     the next Gaussian.
`LearnedPredictor` puts the video predictor behind the same interface as the sim oracle.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from gvf_data.camera import Camera
from gvf_data.env import TabletopEnv
from gvf_data.tasks import TaskInstance, task_pixels
from policies.cem import CEMConfig, PlanResult, pixel_cost, plan
from policies.oracle_predictor import Prediction
from policies.warp import point_maps


@dataclass(frozen=True)
class MPCConfig:
    """How the agent replans."""

    cem: CEMConfig = field(default_factory=CEMConfig)
    """The CEM settings of each replan."""
    replan_every: int = 3
    """Control steps executed from each plan before replanning."""
    warm_start: bool = True
    """Start the Gaussian from the previous best sequence shifted by the executed steps."""
    temperature: float = 1.0
    """Sampling temperature of the proposal model in iteration 0."""

    def __post_init__(self):
        if not 1 <= self.replan_every <= self.cem.horizon:
            raise ValueError(f"replan_every must be in [1, horizon={self.cem.horizon}], got {self.replan_every}")


class LearnedPredictor:
    """The video predictor with the oracle's interface: `set_context(...)`, then `predict(actions)`."""

    def __init__(self, model):
        self.model, self.device = model.eval(), next(model.parameters()).device  # inputs go where the model is
        self.config = model.config

    def set_context(self, frames: np.ndarray, state: np.ndarray, actions: np.ndarray, designated: np.ndarray,
                    first_designated: np.ndarray | None = None) -> None:
        """frames (C, H, W, 3) uint8 spaced action_repeat steps apart, state (S,) at the first of them,
        actions ((C-1) k, A) between them, designated (D, 2) pixels (camera coordinates) at the last frame
        and, if known, the same points in the first frame (`first_designated`)."""
        h, w = frames.shape[1:3]
        self.frames = torch.as_tensor(frames, device=self.device).permute(0, 3, 1, 2).float().div(255.0)  # (C, 3, H, W)
        self.state = torch.as_tensor(state, dtype=torch.float32, device=self.device)
        self.past = torch.as_tensor(actions, dtype=torch.float32, device=self.device).reshape(-1, self.config.action_dim)
        self.maps = point_maps(np.asarray(designated)[None], h, w).to(self.device)  # (1, D, H, W)
        self.first_maps = point_maps(np.asarray(first_designated)[None], h, w).to(self.device) if first_designated is not None else self.maps

    @torch.no_grad()
    def predict(self, actions: np.ndarray) -> Prediction:
        """(M, T, A) action sequences (T a multiple of action_repeat) -> one predicted frame per model step."""
        m = actions.shape[0]
        future = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=self.device)
        acts = torch.cat([self.past.expand(m, -1, -1), future], dim=1)  # (M, (C-1)k + T, A)
        out = self.model.rollout(self.frames.expand(m, -1, -1, -1, -1), self.state.expand(m, -1), acts,
                                 pixel_maps=self.maps.expand(m, -1, -1, -1), first_maps=self.first_maps.expand(m, -1, -1, -1))
        c = self.config.context_frames
        images = (out.images[:, c - 1:].clamp(0, 1) * 255).round().byte().permute(0, 1, 3, 4, 2).cpu().numpy()
        return Prediction(images, out.pixel_maps.cpu().numpy(), out.states[:, c - 1:].cpu().numpy())


class VisualMPC:
    """Acts in `env` on `task` by replanning; `act(obs)` is called once per control step."""

    def __init__(self, task: TaskInstance, env: TabletopEnv, rng: np.random.Generator, predictor, cfg: MPCConfig,
                 proposal=None, record: bool = False):
        self.task, self.env, self.rng, self.predictor, self.cfg, self.proposal = task, env, rng, predictor, cfg, proposal
        self.camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
        _, self.goal_pixels = task_pixels(task, self.camera)  # (D, 2)
        device = next(proposal.parameters()).device if proposal is not None else "cpu"
        self.generator = torch.Generator(device).manual_seed(int(rng.integers(2**62)))
        self.frames, self.states, self.actions, self.queue, self.mean = [], [], [], [], None
        self.pixels = []  # designated pixels at every step (the first context frame's are the first-frame maps')
        self.record, self.plans = record, []  # per replan: (step, designated, PlanResult, best prediction)

    def designated_pixels(self) -> np.ndarray:
        return self.camera.project(self.env.object_centres()[list(self.task.designated)])

    def context(self, obs) -> np.ndarray:
        """Give the predictor its context at the current step (the oracle only needs the simulator's state);
        returns the designated pixels (D, 2)."""
        designated = self.pixels[-1]
        if not isinstance(self.predictor, LearnedPredictor):
            self.predictor.set_context(designated)
            return designated
        k, c = self.predictor.config.action_repeat, self.predictor.config.context_frames
        now = len(self.frames) - 1
        index = [now - k * (c - 1 - i) for i in range(c)]  # frames k steps apart, ending now
        frames = np.stack([self.frames[max(i, 0)] for i in index])
        acts = np.stack([self.actions[j] if j >= 0 else np.zeros(4, np.float32) for j in range(index[0], now)]) if c > 1 else np.zeros((0, 4))
        self.predictor.set_context(frames, self.states[max(index[0], 0)], acts, designated, self.pixels[max(index[0], 0)])
        return designated

    def replan(self, obs) -> PlanResult:
        designated = self.context(obs)
        proposal = None
        if self.proposal is not None:
            from policies.proposal import observation_batch

            device = next(self.proposal.parameters()).device
            batch = {k: v.to(device) for k, v in observation_batch(obs.image, obs.state).items()}
            proposal = lambda n: self.proposal.sample(batch, n, horizon=self.cfg.cem.horizon, temperature=self.cfg.temperature,
                                                      generator=self.generator)[0].cpu().numpy()
        cost = lambda seqs: pixel_cost(self.predictor.predict(seqs).pixel_maps, self.goal_pixels)
        result = plan(cost, self.cfg.cem, self.rng, proposal, self.mean if self.cfg.warm_start else None)
        n = self.cfg.replan_every
        self.queue = list(result.best[:n])
        self.mean = np.concatenate([result.best[n:], np.zeros((n, result.best.shape[1]))])  # the plan shifted by n steps
        if self.record:
            self.plans.append((len(self.actions), designated, result, self.predictor.predict(result.best[None])))
        return result

    def act(self, obs) -> np.ndarray:
        self.frames.append(obs.image)
        self.states.append(obs.state)
        self.pixels.append(self.designated_pixels())
        if not self.queue:
            self.replan(obs)
        action = np.asarray(self.queue.pop(0), dtype=np.float32)
        self.actions.append(action)
        return action
