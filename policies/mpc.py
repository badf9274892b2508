"""Visual MPC (paper, Algorithm 1): replan with CEM over a predictor's futures, execute, replan.

Every `replan_every` control steps the agent
  1. finds the designated pixels: the current image positions of the designated objects (as the
     visual_foresight simulation benchmark does, from the simulator; the goal pixels come from the task),
  2. gives the predictor its context (the last frames and actions, or the simulator's state),
  3. runs CEM (policies/cem.py): iteration 0 from the proposal model given the current image and state
     (guided; `near_grasp` keeps the samples that descend nearest its grasp head's point) or from a Gaussian (plain visual MPC), ranked by the pixel-distance cost of equation 9,
  4. executes the first `replan_every` actions of the best sequence; the rest, shifted, warm-starts
     the next Gaussian.
`LearnedPredictor` puts the video predictor behind the same interface as the sim oracle
(policies/prediction.Predictor). Each replan also scores two fixed candidates beside the samples, keeping
still and the previous plan shifted, so the chosen plan is never predicted to do worse than either. With
`to_budget` a replan near the episode's end scores only the steps the episode has left. Given an `exact` predictor
too (the sim oracle at the world's own physics step, beside a coarser one that ranks), each replan re-predicts its
`recheck` best sequences and the fixed candidates with it and executes the best of those by it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from gvf_data.camera import Camera
from gvf_data.env import TabletopEnv
from gvf_data.tasks import TaskInstance, task_pixels
from gvf.policies.cem import CEMConfig, PlanResult, plan
from gvf.policies.prediction import PlanningContext, Prediction, Predictor, context_from_history
from gvf.policies.warp import point_maps


@dataclass(frozen=True)
class MPCConfig:
    """How the agent replans."""

    cem: CEMConfig = field(default_factory=CEMConfig)
    """The CEM settings of each replan."""
    replan_every: int = 3
    """Control steps executed from each plan before replanning."""
    warm_start: bool = True
    """Start the Gaussian from the previous best sequence shifted by the executed steps."""
    temperature: float = 0.5
    """Sampling temperature of the proposal model in iteration 0 (the paper's 1; at 0.5 a proposal's samples grasp the
    tool about twice as often, docs/experiments/proposal.md)."""
    near_grasp: int = 4
    """Iteration 0 draws near_grasp times the proposal samples it needs and keeps those whose first descent lies
    nearest the proposal's own grasp point (ProposalPolicy.sample_near_grasp; needs its grasp head); 1 = plain, the
    paper's (the oracle with 4: docs/experiments/ceiling.md)."""
    to_budget: bool = False
    """Score only the steps left in the task's budget: near the end the predicted horizon shrinks to min(H, steps
    left), rounded up to the predictor's action repeat (not in the paper, whose H is fixed). The sequences keep H
    actions; those past the end are never executed, so predicting them is work the run cannot use."""
    recheck: int = 0
    """With an exact predictor beside the one that ranks (VisualMPC's `exact`): how many of the lowest-cost sequences
    of all CEM iterations it re-predicts, with the fixed candidates, to choose the plan by (0: none; not in the paper)."""

    def __post_init__(self):
        if not 1 <= self.replan_every <= self.cem.horizon:
            raise ValueError(f"replan_every must be in [1, horizon={self.cem.horizon}], got {self.replan_every}")
        if self.near_grasp < 1:
            raise ValueError(f"near_grasp must be >= 1 (1 = plain proposal sampling), got {self.near_grasp}")
        if self.recheck < 0:
            raise ValueError(f"recheck must be >= 0 sequences (0: none), got {self.recheck}")


PAPER = {"temperature": 1.0, "near_grasp": 1, "proposal_share": 0.5}
"""The paper's planner settings where the defaults differ (`--preset paper`): plain proposal sampling at temperature 1,
half of iteration 0 from the proposal and half from the Gaussian (proposal_share is CEMConfig's)."""


class LearnedPredictor:
    """The video predictor as a `Predictor`: `set_context(PlanningContext)`, then `predict(actions)`."""

    def __init__(self, model):
        self.model, self.device = model.eval(), next(model.parameters()).device  # inputs go where the model is
        self.config = model.config
        self.action_repeat, self.context_frames = model.config.action_repeat, model.config.context_frames

    def set_context(self, context: PlanningContext) -> None:
        """Frames (C, H, W, 3) spaced action_repeat steps apart, the state at the first, the actions between, and
        the designated pixels now and in the first frame."""
        h, w = context.frames.shape[1:3]
        self.frames = torch.as_tensor(context.frames, device=self.device).permute(0, 3, 1, 2).float().div(255.0)  # (C, 3, H, W)
        self.state = torch.as_tensor(context.state, dtype=torch.float32, device=self.device)
        self.past = torch.as_tensor(context.actions, dtype=torch.float32, device=self.device).reshape(-1, self.config.action_dim)
        self.maps = point_maps(np.asarray(context.designated)[None], h, w).to(self.device)  # (1, D, H, W)
        self.first_maps = point_maps(np.asarray(context.first_designated)[None], h, w).to(self.device)

    @torch.no_grad()
    def predict(self, actions: np.ndarray, images: bool = True) -> Prediction:
        """(M, T, A) action sequences (T a multiple of action_repeat) -> one predicted frame per model step."""
        m = actions.shape[0]
        future = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=self.device)
        acts = torch.cat([self.past.expand(m, -1, -1), future], dim=1)  # (M, (C-1)k + T, A)
        out = self.model.rollout(self.frames.expand(m, -1, -1, -1, -1), self.state.expand(m, -1), acts,
                                 pixel_maps=self.maps.expand(m, -1, -1, -1), first_maps=self.first_maps.expand(m, -1, -1, -1),
                                 details=False)
        c = self.config.context_frames
        frames = (out.images[:, c - 1:].clamp(0, 1) * 255).round().byte().permute(0, 1, 3, 4, 2).cpu().numpy() if images else None
        return Prediction(frames, out.pixel_maps.cpu().numpy(), out.states[:, c - 1:].cpu().numpy())


class VisualMPC:
    """Acts in `env` on `task` by replanning; `act(obs)` is called once per control step."""

    def __init__(self, task: TaskInstance, env: TabletopEnv, rng: np.random.Generator, predictor: Predictor, cfg: MPCConfig,
                 proposal=None, record: bool = False, exact: Predictor | None = None):
        self.task, self.env, self.rng, self.predictor, self.cfg, self.proposal = task, env, rng, predictor, cfg, proposal
        self.exact = exact  # rechecks the best plans where `predictor` is a cheaper approximation (cfg.recheck)
        self.camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
        _, self.goal_pixels = task_pixels(task, self.camera)  # (D, 2)
        device = next(proposal.parameters()).device if proposal is not None else "cpu"
        self.generator = torch.Generator(device).manual_seed(int(rng.integers(2**62)))
        self.frames, self.states, self.actions, self.queue, self.mean = [], [], [], [], None
        self.pixels = []  # designated pixels at every step (the first context frame's are the first-frame maps')
        self.record, self.plans = record, []  # per replan: (step, designated, PlanResult, best prediction)
        self.replans = 0  # how many times this episode planned (gvf eval reports the seconds per replan)

    def designated_pixels(self) -> np.ndarray:
        return self.camera.project(self.env.object_centres()[list(self.task.designated)])

    def context(self) -> PlanningContext:
        """The predictor's context now (policies/prediction.context_from_history)."""
        return context_from_history(self.frames, self.states, self.actions, self.pixels, self.predictor.action_repeat,
                                    self.predictor.context_frames, len(self.cfg.cem.action_limit))

    def scored_steps(self) -> int:
        """How many of a sequence's H steps the cost scores: all, or with `to_budget` those the episode has left."""
        h = self.cfg.cem.horizon
        if not self.cfg.to_budget:
            return h
        left, r = max(1, self.task.steps - len(self.actions)), self.predictor.action_repeat
        return min(h, -(-left // r) * r)  # the learned predictor predicts one frame per r actions

    def replan(self, obs) -> PlanResult:
        context = self.context()
        self.predictor.set_context(context)
        designated = context.designated
        proposal = None
        if self.proposal is not None:
            from gvf.policies.proposal import observation_batch

            device = next(self.proposal.parameters()).device
            pixels = self.proposal.task_pixels(designated, self.goal_pixels)  # None for the paper's proposal
            batch = {k: v.to(device) for k, v in observation_batch(obs.image, obs.state, pixels=pixels).items()}
            kwargs = dict(horizon=self.cfg.cem.horizon, temperature=self.cfg.temperature, generator=self.generator)
            if self.cfg.near_grasp > 1:  # keep the samples that descend where the model's grasp head reads the grasp
                env = self.env.config
                proposal = lambda n: self.proposal.sample_near_grasp(batch, n, self.cfg.near_grasp, env.reflex_close_height,
                                                                     env.max_delta, **kwargs)[0].cpu().numpy()
            else:
                proposal = lambda n: self.proposal.sample(batch, n, **kwargs)[0].cpu().numpy()
        scored = self.scored_steps()
        cost_by = lambda predictor: lambda seqs: predictor.predict(seqs[:, :scored], images=False).cost(self.goal_pixels)
        h, a = self.cfg.cem.horizon, len(self.cfg.cem.action_limit)
        fixed = [np.zeros((h, a))] + ([self.mean] if self.mean is not None else [])  # keep still; the previous plan, shifted
        recheck = None
        if self.exact is not None and self.cfg.recheck:
            self.exact.set_context(context)
            recheck = cost_by(self.exact)
        result = plan(cost_by(self.predictor), self.cfg.cem, self.rng, proposal, self.mean if self.cfg.warm_start else None, candidates=fixed,
                      recheck=recheck, recheck_top=self.cfg.recheck)
        n = self.cfg.replan_every
        self.replans += 1
        self.queue = list(result.best[:n])
        self.mean = np.concatenate([result.best[n:], np.zeros((n, result.best.shape[1]))])  # the plan shifted by n steps
        if self.record:
            self.plans.append((len(self.actions), designated, result, self.predictor.predict(result.best[None])))
        return result

    def close(self) -> None:
        """Release the predictors that own simulators (the oracle's)."""
        for predictor in (self.predictor, self.exact):
            if hasattr(predictor, "close"):
                predictor.close()

    def act(self, obs) -> np.ndarray:
        self.frames.append(obs.image)
        self.states.append(obs.state)
        self.pixels.append(self.designated_pixels())
        if not self.queue:
            self.replan(obs)
        action = np.asarray(self.queue.pop(0), dtype=np.float32)
        self.actions.append(action)
        return action
