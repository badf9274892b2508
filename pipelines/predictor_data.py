"""The video predictor's examples, cut from episodes in memory (pipelines/training.Episodes): sequences of frames
with the robot's state and every control action between them, and the designated-pixel targets of tracked object
points. Training, `gvf eval predictor`, `gvf view --predictor` and the benchmarks cut them the same way.

A sequence is `sequence_length` frames spaced `action_repeat` control steps apart; past an episode's end its last
frame is held and the actions are zero (a short demo is padded rather than dropped).
"""

from __future__ import annotations

import numpy as np
import torch

from gvf_data.camera import Camera
from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.env import EnvConfig, env_slots
from gvf.pipelines.training import Episodes, images_tensor
from gvf.policies.predictor import PredictorConfig
from gvf.policies.warp import point_maps, point_pixels


def sequence_frames(starts: np.ndarray, ends: np.ndarray, cfg: PredictorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame indices (B, T), action indices (B, (T-1)k) and which actions are real (B, (T-1)k) of sequences
    starting at `starts` in episodes ending (one past the last frame) at `ends`: past the end the last frame
    is held and the actions are zero (a short demo is padded rather than dropped)."""
    frames = starts[:, None] + cfg.action_repeat * np.arange(cfg.sequence_length)[None]
    acts = starts[:, None] + np.arange((cfg.sequence_length - 1) * cfg.action_repeat)[None]
    last = np.asarray(ends)[:, None] - 1
    return np.minimum(frames, last), np.minimum(acts, last), acts < last


def sequence_batch(ep: Episodes, starts: np.ndarray, cfg: PredictorConfig, device: str, ends: np.ndarray | None = None) -> dict:
    """Sequences starting at frames `starts` (B,): images (B, T, 3, H, W), states (B, T, S), actions (B, (T-1)k, A);
    `ends` (B,) the ends of their episodes (default: the data's end)."""
    ends = np.full(len(starts), len(ep.images)) if ends is None else ends
    frames, acts, real = sequence_frames(np.asarray(starts), ends, cfg)
    return {IMAGE_KEY: images_tensor(ep.images[frames], device), STATE_KEY: torch.as_tensor(ep.state[frames], device=device),
            ACTION_KEY: torch.as_tensor(ep.action[acts] * real[..., None], device=device), "frames": frames}


def object_pixels(env_state: np.ndarray, camera: Camera, items_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(..., E) environment states -> (..., K, 2) projected object positions and (..., K) presence: in the scene
    and in view (an object pushed off the table falls and projects thousands of pixels away).

    items_only: the tool slots count as absent. Designated pixels are items (a task's pieces), never the tool:
    the tool moves with the hand, so tracking it rewards 'what is near the hand moves'
    (docs/experiments/predictions_that_move.md)."""
    slots = env_slots(env_state)
    pix = camera.project(slots[..., 1:4].reshape(-1, 3)).reshape(*slots.shape[:-1], 2)
    in_view = (pix >= 0).all(-1) & (pix[..., 0] <= camera.width) & (pix[..., 1] <= camera.height)
    present = (slots[..., 0] > 0.5) & in_view
    if items_only:
        present = present & (np.arange(slots.shape[-2]) >= EnvConfig().max_tools)
    return pix, present


def travel(pix: np.ndarray, context: int) -> np.ndarray:
    """pix (B, T, K, 2) -> (B, K) how far (px) each object gets from where it was at the last context frame."""
    return np.linalg.norm(pix[:, context:] - pix[:, context - 1:context], axis=-1).max(1)


def tracked_point(pix: np.ndarray, present: np.ndarray, context: int, moved: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The object point to track in each sequence: the present one that moves most after the context.

    pix (B, T, K, 2), present (B, T, K) (and their `travel`, if known) -> (index (B,), its largest image
    displacement (B,) in px, 0 where no object is present)."""
    moved = travel(pix, context) if moved is None else moved  # (B, K)
    visible = present.all(1)  # (B, K) in view at every frame: its whole path can be supervised
    pick = np.argmax(np.where(visible, moved, -1), axis=1)
    rows = np.arange(len(pick))
    return pick, np.where(visible[rows, pick], moved[rows, pick], 0.0)  # nothing in view: it moved 0


def track_targets(ep: Episodes, frames: np.ndarray, cfg: PredictorConfig, camera: Camera) -> dict:
    """Two object points per sequence: the most-moving one (map 0) and one that stays put (map 1; `still` says
    whether there was one): their one-hot maps at the last context frame and the first frame, the moving one's
    true positions (B, T - C, 2) (camera coordinates), how far it moves (B,) after the context, and where both
    start (B, 2, 2)."""
    h, w = cfg.image_shape[1:]
    c = cfg.context_frames
    pix, present = object_pixels(ep.env_state[frames], camera)  # (B, T, K, 2), (B, T, K)
    distance = travel(pix, c)  # (B, K)
    pick, moved = tracked_point(pix, present, c, distance)
    calm = present.all(1) & (distance < 0.5)
    still = calm.any(1)
    other = np.where(still, np.argmax(calm, axis=1), pick)
    rows = np.arange(len(pick))
    both = np.stack([pick, other], 1)  # (B, 2)
    return {"maps": point_maps(pix[rows[:, None], c - 1, both], h, w), "first_maps": point_maps(pix[rows[:, None], 0, both], h, w),
            "start": point_pixels(pix[rows[:, None], c - 1, both], h, w) + 0.5, "truth": pix[rows, c:, pick],
            "moved": moved, "still": still}


def supervision_points(ep: Episodes, frames: np.ndarray, cfg: PredictorConfig, camera: Camera, rng: np.random.Generator,
                       count: int = 4, items_only: bool = True, balance: bool = False) -> dict:
    """Object points to supervise per sequence: the most-moving one and up to count - 1 other present objects at
    random, moving or not, the most-moving one weighted as much as the others together. The most-moving point
    alone (count 1, the default) teaches that whatever is near the hand moves (static points predicted 15 px off);
    with others, weighted alike or so, 'nothing moves' was the cheapest answer at step 500
    (docs/experiments/predictions_that_move.md).
    balance: the points that move (> 1 px after the context) and those that stay put get equal total weight in
    the batch, however rare moving ones are.
    maps / first_maps (B, count, H, W), truth (B, T - C, count, 2), weight (B, count)."""
    h, w = cfg.image_shape[1:]
    c = cfg.context_frames
    pix, present = object_pixels(ep.env_state[frames], camera, items_only)  # (B, T, K, 2), (B, T, K)
    distance, visible = travel(pix, c), present.all(1)  # (B, K) each
    pick, _ = tracked_point(pix, present, c, distance)
    b, k = present.shape[0], present.shape[2]
    chosen, weight = np.repeat(pick[:, None], count, 1), np.zeros((b, count), np.float32)
    weight[:, 0] = 1.0
    for i in range(b):
        others = [j for j in rng.permutation(k) if visible[i, j] and j != pick[i]][:count - 1]
        chosen[i, 1:1 + len(others)], weight[i, 1:1 + len(others)] = others, 1.0
        weight[i, 0] = max(1, len(others)) if visible[i, pick[i]] else 0.0  # no item in view: nothing to track
    rows = np.arange(b)[:, None]
    if balance:
        moving = distance[rows, chosen] > 1.0  # (B, count)
        w_move, w_still = weight[moving].sum(), weight[~moving].sum()
        if w_move > 0 and w_still > 0:
            weight = np.where(moving, weight * (w_still / w_move), weight).astype(np.float32)
    return {"maps": point_maps(pix[rows, c - 1, chosen], h, w), "first_maps": point_maps(pix[rows, 0, chosen], h, w),
            "truth": pix[:, c:][rows[:, :, None], np.arange(pix.shape[1] - c)[None, :, None], chosen[:, None, :]], "weight": weight}


def span(cfg: PredictorConfig) -> int:
    """Frames one training sequence covers."""
    return (cfg.sequence_length - 1) * cfg.action_repeat + 1


def min_frames(cfg: PredictorConfig) -> int:
    """The shortest episode a sequence can be cut from (padded past its end): the context and one step more."""
    return cfg.context_frames * cfg.action_repeat + 1


HELD_TRAVEL = 0.015  # m: a tool carried this far from where it lay, with the reflex closed, is held


def sample_starts(ep: Episodes, rng: np.random.Generator, batch: int, length: int,
                  weights: tuple[float, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of `batch` random sequences of `length` frames: an episode drawn by `weights`, then a start in it
    where the sequence fits (a short episode: its first frame)."""
    e = ep.draw(rng, batch, weights)
    room = np.maximum(ep.ends[e] - ep.starts[e] - length + 1, 1)
    return ep.starts[e] + (rng.random(batch) * room).astype(int), ep.ends[e]


def sample_sequences(ep: Episodes, rng: np.random.Generator, batch: int, cfg: PredictorConfig, device: str,
                     weights: tuple[float, ...] | None = None) -> dict:
    starts, ends = sample_starts(ep, rng, batch, span(cfg), weights)
    return sequence_batch(ep, starts, cfg, device, ends)


def points_batch(ep: Episodes, starts: np.ndarray, ends: np.ndarray, horizon: int, camera: Camera, device: str) -> dict:
    """Open-loop sequences for the points predictor (policies/points.py) from frames `starts` (B,) of episodes ending at
    `ends`: the frame (B, 3, H, W), the state (B, S), the next `horizon` actions (B, T, A; zeros past the episode's end,
    where its last frame is held), and every item in view at the start as a point: "pixels" (B, D, 2) where it is then,
    "truth" (B, T, D, 2) where it is after each step, "valid" (B, T, D) whether it is there and in view; "held" (B, T)
    whether the hand holds a tool after each step (closed, and a tracked tool carried off its place)."""
    starts, ends = np.asarray(starts), np.asarray(ends)
    frames = np.minimum(starts[:, None] + np.arange(horizon + 1)[None], ends[:, None] - 1)  # (B, T + 1)
    acts = starts[:, None] + np.arange(horizon)[None]
    real = acts < ends[:, None] - 1
    pix, present = object_pixels(ep.env_state[frames], camera)  # (B, T + 1, K, 2), (B, T + 1, K)
    valid = present[:, :1] & present[:, 1:]  # (B, T, K)
    start = np.where(present[:, 0, :, None], pix[:, 0], 0.0)  # an absent item's slot: a placeholder, never scored
    # whether the hand holds a tool during each step, as a tracker of the tools sees it: the reflex closed and a tool
    # carried more than HELD_TRAVEL from where it lay at the start
    env = ep.env_state[frames]  # (B, T + 1, E)
    slots = env_slots(env)[:, :, :EnvConfig().max_tools]  # (B, T + 1, tools, fields)
    carried = (np.linalg.norm(slots[:, 1:, :, 1:3] - slots[:, :1, :, 1:3], axis=-1) > HELD_TRAVEL) & (slots[:, :1, :, 0] > 0.5)
    held = (env[:, 1:, 0] > 0.5) & carried.any(-1)  # (B, T): closed after the step, a tool carried
    return {IMAGE_KEY: images_tensor(ep.images[starts], device), STATE_KEY: torch.as_tensor(ep.state[starts], device=device),
            ACTION_KEY: torch.as_tensor(ep.action[np.minimum(acts, len(ep.action) - 1)] * real[..., None], device=device),
            "pixels": torch.as_tensor(start, dtype=torch.float32, device=device),
            "truth": torch.as_tensor(np.where(valid[..., None], pix[:, 1:], 0.0), dtype=torch.float32, device=device),
            "valid": torch.as_tensor(valid, device=device), "held": torch.as_tensor(held, dtype=torch.float32, device=device)}


def all_sequences(ep: Episodes, cfg: PredictorConfig, stride: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(start frames, episode ends) of non-overlapping sequences in every episode (deterministic: validation and
    evaluation); an episode shorter than a sequence gives one, padded."""
    stride = stride or span(cfg)
    starts = [np.arange(s, max(e - span(cfg) + 1, s + 1), stride) for s, e in zip(ep.starts, ep.ends)]
    return np.concatenate(starts), np.concatenate([np.full(len(st), e) for st, e in zip(starts, ep.ends)])
