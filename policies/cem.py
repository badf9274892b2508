"""The cross-entropy method over action sequences, with demonstration guidance (paper, Algorithm 1).

Iteration 0 takes its M samples from the action proposal model (all of them, or a share mixed with
Gaussian samples: the paper's tool-or-no-tool experiment uses 50/50); later iterations sample a
Gaussian (full covariance over the flattened sequence) fitted to the k lowest-cost sequences. Without
proposal samples this is plain visual MPC. The cost of a batch of sequences comes from a predictor;
`pixel_cost` is the paper's equation 9 on predicted designated-pixel maps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from gvf_data.env import EnvConfig
from gvf.policies.warp import expected_distance


@dataclass(frozen=True)
class CEMConfig:
    """CEM settings (defaults as the paper: M = 100, H = 21, 3 iterations)."""

    samples: int = 100
    """M: sequences per iteration."""
    horizon: int = 21
    """H: actions per sequence."""
    iterations: int = 3
    """CEM iterations."""
    elites: int = 10
    """k: lowest-cost sequences the Gaussian is fitted to."""
    init_std: tuple[float, float, float, float] = (0.02, 0.02, 0.02, 0.1)
    """Per-dimension std of Gaussian samples in iteration 0 (and the floor added to later covariances, squared x 1e-2)."""
    proposal_share: float = 1.0
    """Share of iteration-0 samples drawn from the proposal model (0: plain visual MPC; 0.5: the paper's mix)."""
    action_limit: tuple[float, float, float, float] = field(default_factory=lambda: EnvConfig().max_delta)
    """Samples are clipped to the env's action limits (EnvConfig.max_delta)."""
    action_repeat: int = 1
    """Gaussian samples hold each action for this many steps (visual_foresight uses 3); proposal samples are free."""

    def __post_init__(self):
        if self.samples < 2 or self.horizon < 1 or self.iterations < 1:
            raise ValueError("need samples >= 2, horizon >= 1 and iterations >= 1")
        if not 1 <= self.elites <= self.samples:
            raise ValueError(f"elites must be in [1, samples={self.samples}], got {self.elites}")
        if self.action_repeat < 1 or self.horizon % self.action_repeat:
            raise ValueError(f"action_repeat ({self.action_repeat}) must divide the horizon ({self.horizon})")
        if not 0.0 <= self.proposal_share <= 1.0:
            raise ValueError(f"proposal_share must be in [0, 1], got {self.proposal_share}")

    @property
    def proposal_samples(self) -> int:
        """How many of iteration 0's samples come from the proposal (when there is one); the Gaussian draws the rest."""
        return int(round(self.proposal_share * self.samples))


@dataclass
class PlanResult:
    """The best sequence and what every iteration tried (for logging)."""

    best: np.ndarray
    """(H, A) the lowest-cost sequence seen."""
    best_cost: float
    samples: list[np.ndarray]
    """Per iteration, (M, H, A) sequences."""
    costs: list[np.ndarray]
    """Per iteration, (M,) their costs."""
    rechecked: tuple[np.ndarray, np.ndarray] | None = None
    """With a recheck: the indices into all iterations' samples, concatenated, and their rechecked costs."""


@torch.no_grad()
def plan(cost: Callable[[np.ndarray], np.ndarray], cfg: CEMConfig, rng: np.random.Generator,
         proposal: Callable[[int], np.ndarray] | None = None, mean: np.ndarray | None = None,
         candidates: list[np.ndarray] = (), recheck: Callable[[np.ndarray], np.ndarray] | None = None,
         recheck_top: int = 0) -> PlanResult:
    """Minimise `cost` ((M, H, A) -> (M,)) over action sequences.

    `proposal(n)` returns n (H, A) sequences from the proposal model; `mean` (H, A) warm-starts the
    Gaussian (e.g. the previous plan shifted by one step); `candidates` are (H, A) sequences scored in
    iteration 0 beside the M samples (keeping still, the previous plan), so the best found is never
    predicted worse than they are. With `recheck` (a costlier, truer cost) the `recheck_top` lowest-cost
    sequences of all iterations and the candidates are scored again by it, and the best of them by it is returned.
    """
    h, a, r = cfg.horizon, len(cfg.init_std), cfg.action_repeat
    hb = h // r  # the Gaussian lives on blocks of r repeated actions
    limit = np.asarray(cfg.action_limit)
    blocks = lambda seqs: np.asarray(seqs, dtype=np.float64).reshape(-1, hb, r, a).mean(2)  # (N, H, A) -> (N, H/r, A)
    mu = np.zeros((hb, a)) if mean is None else blocks(mean)[0]
    cov = np.diag(np.tile(np.square(cfg.init_std), hb))  # (H/r*A, H/r*A)
    floor = cov * 1e-2  # keeps the refit Gaussian from collapsing
    best, best_cost, all_samples, all_costs = None, np.inf, [], []
    for it in range(cfg.iterations):
        # -- sample: iteration 0 from the proposal (and/or the initial Gaussian), then the refit Gaussian
        n_prop = cfg.proposal_samples if (it == 0 and proposal is not None) else 0
        gauss = rng.multivariate_normal(mu.reshape(-1), cov, size=cfg.samples - n_prop).reshape(-1, hb, a).repeat(r, axis=1)
        samples = np.concatenate([np.asarray(proposal(n_prop)).reshape(n_prop, h, a), gauss]) if n_prop else gauss
        if it == 0 and len(candidates):
            samples = np.concatenate([samples, np.asarray(candidates, dtype=np.float64).reshape(-1, h, a)])
        samples = np.clip(samples, -limit, limit)  # (M [+ candidates], H, A)
        # -- rank by predicted cost
        c = np.asarray(cost(samples), dtype=np.float64)  # (M,)
        order = np.argsort(c, kind="stable")
        if c[order[0]] < best_cost:
            best, best_cost = samples[order[0]].copy(), float(c[order[0]])
        all_samples.append(samples)
        all_costs.append(c)
        # -- refit the Gaussian to the elites
        elite = blocks(samples[order[: cfg.elites]]).reshape(cfg.elites, -1)  # (k, H/r*A)
        mu = elite.mean(0).reshape(hb, a)
        cov = (np.cov(elite, rowvar=False) if cfg.elites > 1 else np.zeros_like(cov)) + floor
    rechecked = None
    if recheck is not None and recheck_top > 0:
        # -- recheck: the best of every iteration and the fixed candidates (the last rows of iteration 0), by the truer cost
        pool, pooled = np.concatenate(all_samples), np.concatenate(all_costs)  # (N, H, A), (N,)
        first = len(all_samples[0])
        idx = np.unique(np.concatenate([np.argsort(pooled, kind="stable")[:recheck_top],
                                        np.arange(first - len(candidates), first)]))
        true = np.asarray(recheck(pool[idx]), dtype=np.float64)  # (K,)
        best, best_cost, rechecked = pool[idx[np.argmin(true)]].copy(), float(true.min()), (idx, true)
    return PlanResult(best, best_cost, all_samples, all_costs, rechecked)


def pixel_cost(pixel_maps: Tensor | np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Equation 9: sum over time steps and designated pixels of the expected distance (pixels) to the goal.

    pixel_maps (M, T, D, H, W), each map a distribution; goals (D, 2) goal pixels (x, y) in the camera's
    continuous coordinates (gvf_data.camera: pixel (row i, column j) has its centre at (j + 0.5, i + 0.5)).
    Returns (M,).
    """
    maps = torch.as_tensor(np.asarray(pixel_maps), dtype=torch.float32)
    m, t, d, hh, ww = maps.shape
    centres = torch.as_tensor(np.asarray(goals), dtype=torch.float32).reshape(1, d, 2) - 0.5  # to pixel indices
    goal = centres.expand(m * t, d, 2)
    dist = expected_distance(maps.reshape(m * t, d, hh, ww), goal)  # (M*T, D)
    return dist.reshape(m, t, d).sum(dim=(1, 2)).numpy()
