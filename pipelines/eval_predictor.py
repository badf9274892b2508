"""`gvf eval predictor`: what the planner needs from a predictor, next to the trivial baselines.

On held-out episodes (those the training run recorded as held out, when the dataset is one it trained
on; otherwise every episode), each non-overlapping sequence is predicted from its context frames and
all its actions, with no ground truth afterwards. Per predicted step:
- PSNR and SSIM of the predicted frame, and of the last context frame copied forward (a sanity check:
  perceptual metrics predict planning success poorly, VP2);
- designated-pixel tracking error: a one-hot map at the true image position of an object point (from
  the privileged observation.environment_state) at the last context frame is propagated with the
  predicted transformations and masks; the error is the distance (px) from the map's expected position
  to the point's true projection. The baseline leaves the point in place. Only points that really
  move (more than 1 px over the sequence) are scored: a still point is trivially tracked by both;
- false motion: how far a point of an object that stays put is predicted to drift (px; 0 is right);
- the fingertips: how far the projection of the predicted robot state is from the true one (px): the hand
  transformation moves the fingers from there, so an error of a few px there makes copying the better answer;
- where the masks look on the pixels that change (`changing_pixels`): fed the true frames, on the pixels whose
  colour changes by more than CHANGE from one model step to the next, each candidate's mean mask weight next to
  how often it is the candidate with the smallest error there: a model in the copy trap weighs the previous frame
  where it is almost never right;
- action sensitivity: how much the last predicted frame (mean absolute difference, pixels in [0, 1]) and
  the tracked point (px) change when the actions are shuffled across the batch; a predictor that ignores
  its actions cannot rank action sequences.
Ranking agreement (`ranking_agreement`, with a proposal model): on each task of a suite, M proposal
samples from the situation after N scripted demonstrator steps (`--ranking-after`, 12 by default; 0 = the
first frame) are scored by this predictor and by the sim oracle (the executed truth); the Spearman
correlation of the two costs says whether the two order the samples alike, and the elite gain
(`elite_gain`) what CEM's elites picked by this predictor are worth in the truth's cost.
`learning_curve` scores every checkpoint of a run (tracking at the last step, ranking) and draws a PNG.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gvf_data.camera import Camera
from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.dataset import open_dataset
from gvf.pipelines.predictor_data import all_sequences, min_frames, points_batch, sequence_batch, track_targets
from gvf.pipelines.training import fingerprint, last_checkpoint, load_episodes
from gvf.policies.factory import PREDICTOR, PROPOSERS, load_model, planning_predictor
from gvf.policies.points import PointsModel
from gvf.policies.prediction import PlanningContext, context_from_history
from gvf.policies.predictor import CHANGE
from gvf.policies.warp import expected_pixels


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) in [0, 1] -> (...) peak signal-to-noise ratio (dB)."""
    mse = (a - b).square().mean(dim=(-3, -2, -1)).clamp_min(1e-10)
    return 10 * torch.log10(1.0 / mse)


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 7, sigma: float = 1.5) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> (N,) mean structural similarity (Gaussian window, per channel, Wang et al. 2004)."""
    c1, c2 = 0.01**2, 0.03**2
    x = torch.arange(window, dtype=a.dtype) - window // 2
    g = torch.exp(-x.square() / (2 * sigma**2))
    g = (g / g.sum())[:, None] * (g / g.sum())[None]  # (w, w)
    kernel = g.expand(a.shape[1], 1, window, window)
    blur = lambda t: F.conv2d(t, kernel, groups=a.shape[1])  # valid convolution: no padding artefacts
    mu_a, mu_b = blur(a), blur(b)
    var_a, var_b, cov = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2, blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return s.mean(dim=(-3, -2, -1))


def train_info(checkpoint: Path) -> dict:
    """What the training run recorded (datasets, held-out episodes): from its train_info.json, or, for a run still
    training or one of its checkpoints, from the newest training_state.pt."""
    ck = Path(checkpoint)
    for path in (ck / "train_info.json", ck / "pretrained_model" / "train_info.json"):
        if path.exists():
            return json.loads(path.read_text())
    states = [ck / "training_state.pt", ck.parent / "training_state.pt"]
    newest = last_checkpoint(ck)
    states += [newest / "training_state.pt"] if newest is not None else []
    for path in states:
        if path.exists():
            return torch.load(path, map_location="cpu", weights_only=False)["info"]
    return {}


def held_out_episodes(checkpoint: Path, dataset: Path, cfg, max_episodes: int):
    """(episodes, which) to evaluate on: the run's held-out ones of a training dataset, else the first of another."""
    info = train_info(checkpoint)
    ep = load_episodes((Path(dataset),), min_frames(cfg))
    # Training records its roots as given (relative to where it ran: a pipeline stage, to its run), so a recorded
    # dataset is this one if the roots agree resolved here, or, read from elsewhere, if its contents are the same.
    mine = fingerprint(dataset)
    same = lambda d: Path(d["root"]).resolve() == Path(dataset).resolve() or \
        all(d.get(k) == mine[k] for k in ("sha256", "episodes", "frames"))
    roots = {d["root"] for d in info.get("datasets", []) if same(d)}
    if roots:
        held = {i for r, i in info.get("held_out", []) if r in roots}
        keep = np.array([i for i, e in enumerate(ep.index) if e in held], dtype=int)
        if not len(keep):
            return None, "no held-out episode of this training dataset (evaluate on one collected with another --seed)"
        return ep.subset(keep[:max_episodes]), "held-out episodes of a training dataset"
    return ep.subset(np.arange(min(max_episodes, len(ep.starts)))), "a dataset the model did not train on"


def changing_pixels(model, images: torch.Tensor, states: torch.Tensor, actions: torch.Tensor) -> tuple[np.ndarray, np.ndarray, int]:
    """One-step predictions from true frames (B, T, 3, H, W) -> per candidate, the summed mask weight and the count of
    'smallest error' on the pixels that change, and how many pixels change."""
    steps = images.shape[1] - 1
    out = model.rollout(images, states, actions, true_mask=torch.ones(len(images), steps, dtype=torch.bool))
    target = images[:, 1:]  # (B, T-1, 3, H, W)
    change = (target - images[:, :-1]).abs().mean(2) > CHANGE  # (B, T-1, H, W)
    best = (out.candidates - target[:, :, None]).abs().mean(3).argmin(2)  # (B, T-1, H, W) index of the closest candidate
    k = out.masks.shape[2]
    weight = np.array([(out.masks[:, :, j] * change).sum().item() for j in range(k)])
    closest = np.array([((best == j) & change).sum().item() for j in range(k)])
    return weight, closest, int(change.sum())


@torch.no_grad()
def sequence_quality(model, ep, batch: int = 32, image_metrics: bool = True) -> dict:
    """Per-step PSNR/SSIM (with copy-last), tracking error (with leave-in-place) and action sensitivity."""
    cfg = model.config
    h, w = cfg.image_shape[1:]
    camera = Camera.for_scene(h, w)
    starts, ends = all_sequences(ep, cfg)
    c, steps = cfg.context_frames, cfg.sequence_length - cfg.context_frames
    sums = {k: np.zeros(steps) for k in ("psnr", "psnr_copy", "ssim", "ssim_copy", "track", "track_copy", "still", "tips")}
    tracked, stills, sens_image, sens_point, n_sens = np.zeros(steps), 0, 0.0, 0.0, 0
    weight, closest, changed, pixels = 0.0, 0.0, 0, 0
    for k in range(0, len(starts), batch):
        b = sequence_batch(ep, starts[k:k + batch], cfg, "cpu", ends[k:k + batch])
        t = track_targets(ep, b["frames"], cfg, camera)
        images = b[IMAGE_KEY]
        run = lambda acts: model.rollout(images, b[STATE_KEY][:, 0], acts, pixel_maps=t["maps"], first_maps=t["first_maps"])
        out = run(b[ACTION_KEY])
        pred, true = out.images[:, c - 1:].clamp(0, 1), images[:, c:]  # (B, steps, 3, H, W)
        n = len(pred)
        if image_metrics:
            copy = images[:, c - 1:c].expand_as(true)
            sums["psnr"] += psnr(pred, true).sum(0).numpy()
            sums["psnr_copy"] += psnr(copy, true).sum(0).numpy()
            sums["ssim"] += ssim(pred.flatten(0, 1), true.flatten(0, 1)).reshape(n, steps).sum(0).numpy()
            sums["ssim_copy"] += ssim(copy.flatten(0, 1), true.flatten(0, 1)).reshape(n, steps).sum(0).numpy()
        expected = expected_pixels(out.pixel_maps[:, :, 0]).numpy()  # (B, steps, 2)
        valid = t["moved"] > 1.0
        sums["track"] += (np.linalg.norm(expected - t["truth"], axis=-1) * valid[:, None]).sum(0)
        sums["track_copy"] += (np.linalg.norm(t["start"][:, 0][:, None] - t["truth"], axis=-1) * valid[:, None]).sum(0)
        tracked += valid.sum()
        project = lambda xyz: camera.project(xyz.reshape(-1, 3).numpy()).reshape(n, steps, 2)
        sums["tips"] += np.linalg.norm(project(out.states[:, c - 1:, :3]) - project(b[STATE_KEY][:, c:, :3]), axis=-1).sum(0)
        # false motion: how far a point that stays put is predicted to go
        drift = np.linalg.norm(expected_pixels(out.pixel_maps[:, :, 1]).numpy() - t["start"][:, 1][:, None], axis=-1)  # (B, steps)
        sums["still"] += (drift * t["still"][:, None]).sum(0)
        stills += int(t["still"].sum())
        w_k, c_k, ch = changing_pixels(model, images, b[STATE_KEY][:, 0], b[ACTION_KEY])
        weight, closest, changed, pixels = weight + w_k, closest + c_k, changed + ch, pixels + images[:, 1:, 0].numel()
        if n > 1:  # the same frames with another sequence's actions
            other = run(b[ACTION_KEY].roll(1, dims=0))
            sens_image += (other.images[:, -1] - out.images[:, -1]).abs().mean().item() * n
            sens_point += np.linalg.norm(expected_pixels(other.pixel_maps[:, -1, 0]).numpy() - expected[:, -1], axis=-1).sum()
            n_sens += n
    n = len(starts)
    per_step = [{"psnr": round(float(sums["psnr"][i]) / n, 3), "psnr_copy": round(float(sums["psnr_copy"][i]) / n, 3),
                 "ssim": round(float(sums["ssim"][i]) / n, 4), "ssim_copy": round(float(sums["ssim_copy"][i]) / n, 4),
                 "tracking_px": round(float(sums["track"][i]) / max(tracked[i], 1), 3),
                 "tracking_px_copy": round(float(sums["track_copy"][i]) / max(tracked[i], 1), 3),
                 "still_point_drift_px": round(float(sums["still"][i]) / max(stills, 1), 3),
                 "fingertips_px": round(float(sums["tips"][i]) / n, 3)} for i in range(steps)]
    last = per_step[-1]
    return {"sequences": int(n), "tracked_sequences": int(tracked[0]), "still_sequences": stills, "per_step": per_step,
            "tracking_ratio_last": round(float(last["tracking_px"]) / max(last["tracking_px_copy"], 1e-9), 4),
            "action_sensitivity": {"image": round(float(sens_image) / max(n_sens, 1), 5), "point_px": round(float(sens_point) / max(n_sens, 1), 4),
                                   "sequences": n_sens},
            "changing_pixels": {"share_of_image": round(changed / max(pixels, 1), 4),
                                "mask_weight": {name: round(float(v) / max(changed, 1), 4) for name, v in zip(model.candidate_names, weight)},
                                "closest": {name: round(float(v) / max(changed, 1), 4) for name, v in zip(model.candidate_names, closest)}}}


@torch.no_grad()
def points_quality(model, ep, batch: int = 64) -> dict:
    """The points predictor on held-out sequences (open-loop over its horizon, from each sequence's first frame): per
    step, the error (px) of the points that move by more than 1 px over the sequence next to leaving them in place, and
    the false motion of the points that stay; the action sensitivity as for the video model (shuffled actions)."""
    cfg = model.config
    camera = Camera.for_scene(*cfg.image_shape[1:])
    starts, ends = all_sequences(ep, cfg)
    steps = cfg.horizon
    track, copy, still, n_move, n_still, sens, n_sens = (np.zeros(steps) for _ in range(7))
    for k in range(0, len(starts), batch):
        b = points_batch(ep, starts[k:k + batch], ends[k:k + batch], steps, camera, "cpu")
        run = lambda acts: model.rollout(b[IMAGE_KEY], b[STATE_KEY], acts, b["pixels"]).points  # (B, T, D, 2)
        pred, valid = run(b[ACTION_KEY]), b["valid"]
        moved = (b["truth"] - b["pixels"][:, None]).norm(dim=-1)  # (B, T, D)
        moving = valid & ((moved * valid).amax(1, keepdim=True) > 1.0)
        staying = valid & ~moving
        err = (pred - b["truth"]).norm(dim=-1)
        track += (err * moving).sum((0, 2)).numpy()
        copy += (moved * moving).sum((0, 2)).numpy()
        still += (err * staying).sum((0, 2)).numpy()
        n_move += moving.sum((0, 2)).numpy()
        n_still += staying.sum((0, 2)).numpy()
        if len(pred) > 1:  # the same frames with another sequence's actions
            sens += ((run(b[ACTION_KEY].roll(1, dims=0)) - pred).norm(dim=-1) * valid).sum((0, 2)).numpy()
            n_sens += valid.sum((0, 2)).numpy()
    per_step = [{"tracking_px": round(float(track[i] / max(n_move[i], 1)), 3), "tracking_px_copy": round(float(copy[i] / max(n_move[i], 1)), 3),
                 "still_point_drift_px": round(float(still[i] / max(n_still[i], 1)), 3)} for i in range(steps)]
    last = per_step[-1]
    return {"sequences": int(len(starts)), "tracked_points": int(n_move[-1]), "still_points": int(n_still[-1]), "per_step": per_step,
            "tracking_ratio_last": round(last["tracking_px"] / max(last["tracking_px_copy"], 1e-9), 4),
            "action_sensitivity": {"point_px": round(float(sens[-1] / max(n_sens[-1], 1)), 4), "sequences": int(len(starts))}}


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation of two score vectors (average ranks for ties); 0 when either is constant."""
    def ranks(x):
        order = np.argsort(x, kind="stable")
        r = np.empty(len(x))
        r[order] = np.arange(len(x))
        for v in np.unique(x):  # ties share their mean rank
            r[x == v] = r[x == v].mean()
        return r
    ra, rb = ranks(np.asarray(a, float)), ranks(np.asarray(b, float))
    if ra.std() == 0 or rb.std() == 0:
        return 0.0
    return float(np.corrcoef(ra, rb)[0, 1])


GRASP = "grasp"  # the ranking situation right after the proposal's own first grasp (see ranking_samples)


def ranking_situation(after: int | str) -> int | str:
    """`--ranking-after` as given: a number of demonstrator steps (>= 0) or "grasp"; anything else is refused."""
    if isinstance(after, str) and after.strip().lower() == GRASP:
        return GRASP
    try:
        steps = int(after)
    except (TypeError, ValueError):
        steps = -1
    if steps < 0:
        raise ValueError(f"--ranking-after must be a number of demonstrator steps >= 0 or '{GRASP}' (right after the "
                         f"proposal's own first grasp), got {after!r}")
    return steps


def proposal_samples(proposal, obs, samples: int, horizon: int, seed: int, max_delta, pixels=None) -> np.ndarray:
    """(samples, horizon, A) proposal action sequences from `obs` (and the task's `pixels`, proposal.task_pixels, for a
    model that reads them), clipped to the env's limits as it would clip them."""
    from gvf.policies.proposal import observation_batch

    device = next(proposal.parameters()).device
    batch = {k: v.to(device) for k, v in observation_batch(obs.image, obs.state, pixels=pixels).items()}
    gen = torch.Generator(device).manual_seed(seed)
    seqs = proposal.sample(batch, samples, horizon=horizon, generator=gen)[0].cpu().numpy()
    return np.clip(seqs, -np.asarray(max_delta), max_delta)


def first_grasp(env, proposal, obs, seed: int, horizon: int, tries: int = 16, pixels=None) -> np.ndarray | None:
    """The actions of the first of `tries` proposal samples from `obs` (and `pixels`, see proposal_samples) that lifts a
    tool, up to the step it does (the situation a planner that grasped on the proposal alone replans from); None when
    none of them lifts one. The env is left where it was."""
    # seed + 1: another stream than the ranked samples' (seed)
    seqs = proposal_samples(proposal, obs, tries, horizon, seed + 1, env.config.max_delta, pixels)
    start = env.snapshot()
    try:
        for seq in seqs:
            env.restore(start)
            for t, action in enumerate(seq):
                env.step(action)
                if env.tool_lifted:
                    return seq[:t + 1]
        return None
    finally:
        env.restore(start)


def ranking_samples(proposal_path: Path, tasks: list, samples: int, horizon: int, after: int | str = 12,
                    seed: int = 0) -> list[dict]:
    """Per task, the situation the samples start from, M proposal samples from there and their sim-oracle cost (the
    truth), computed once and shared by every checkpoint scored. The situation: after `after` steps of the scripted
    demonstrator (12: the tool in hand and near the pieces; from the first frame nothing moves within a horizon and
    every sample ties), or, with after = "grasp", right after the proposal's own first sample that lifts a tool
    (where the demonstrator puts the tool is not where a planner's own grasp leaves it); a task where none of 16
    samples lifts one is left out. Each case keeps the truth's cost and its designated points (M, T, D, 2) per step."""
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import task_pixels
    from gvf.pipelines.demonstrator import ScriptedDemonstrator
    from gvf.policies.oracle_predictor import SimOraclePredictor

    after = ranking_situation(after)
    proposal = load_model(proposal_path, PROPOSERS).eval()
    out = []
    for spec in tasks:
        task = spec.instance()
        env = TabletopEnv()
        try:
            obs = env.reset(task.layout, task.allowed_region)
            camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
            _, goals = task_pixels(task, camera)
            designated = lambda: camera.project(env.object_centres()[list(task.designated)])
            if after == GRASP:
                plan = first_grasp(env, proposal, obs, seed, horizon, pixels=proposal.task_pixels(designated(), goals))
                if plan is None:
                    continue
                act, steps = (lambda _obs, queue=iter(plan): next(queue)), len(plan)
            else:
                act, steps = ScriptedDemonstrator(task, env, np.random.default_rng(seed)).act, after
            frames, states, actions, pixels = [obs.image], [obs.state], [], [designated()]
            for _ in range(steps):
                actions.append(np.asarray(act(obs), np.float32))
                obs = env.step(actions[-1])
                frames.append(obs.image), states.append(obs.state), pixels.append(designated())
            seqs = proposal_samples(proposal, obs, samples, horizon, seed, env.config.max_delta, proposal.task_pixels(pixels[-1], goals))
            oracle = SimOraclePredictor(env)
            oracle.set_context(PlanningContext.of_pixels(pixels[-1]))
            truth = oracle.predict(seqs, images=False)
            oracle.close()
        finally:
            env.close()
        out.append({"task": spec.name, "history": (frames, states, actions, pixels), "goals": goals, "samples": seqs,
                    "oracle_cost": truth.cost(goals), "oracle_points": truth.points, "start_step": steps})
    return out


def elite_gain(learned: np.ndarray, truth: np.ndarray, elites: int = 10) -> float:
    """What picking the elites by the learned cost is worth, in the truth's cost: (mean of all - mean of the learned
    elites) / (mean of all - mean of the true elites). 1 = the planner's refit starts from the samples the truth
    would pick, 0 = from a random draw, below 0 = worse than random; 0 when every sample costs the same.
    `elites` is capped at a quarter of the samples, so that some are left to be wrong about. Samples the learned
    cost ties at the elite boundary count by the mean of their truth (ties broken at random, in expectation): a
    predictor that predicts the same for every sample gains exactly 0, not whatever the samples' order gives."""
    learned, truth = np.asarray(learned, float), np.asarray(truth, float)
    k = max(1, min(elites, len(truth) // 4))
    mean, best = truth.mean(), np.sort(truth)[:k].mean()
    if mean - best <= 1e-9:
        return 0.0
    edge = np.sort(learned)[k - 1]
    inside, tied = learned < edge, learned == edge
    picked = truth[inside].sum() + (k - inside.sum()) * truth[tied].mean()  # the boundary's share of k, at its mean
    return float((mean - picked / k) / (mean - best))


@torch.no_grad()
def predict_case(pred, case: dict):
    """The learned predictor's Prediction of a ranking case's samples (ranking_samples), from the case's history."""
    pred.set_context(context_from_history(*case["history"], pred.action_repeat, pred.context_frames, pred.model.config.action_dim))
    return pred.predict(case["samples"], images=False)


def replay_case(task, case: dict):
    """A fresh TabletopEnv in a ranking case's situation: `task` (the case's, instanced) reset and the case's own actions
    played; refused if the pieces do not land where the case recorded them (the situation must be the same)."""
    from gvf_data.env import TabletopEnv

    env = TabletopEnv()
    env.reset(task.layout, task.allowed_region)
    for action in case["history"][2]:
        env.step(np.asarray(action, np.float32))
    camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
    if not np.allclose(camera.project(env.object_centres()[list(task.designated)]), case["history"][3][-1], atol=1e-6):
        env.close()
        raise RuntimeError(f"{case['task']}: replaying the case's actions put the pieces elsewhere than the case recorded")
    return env


@torch.no_grad()
def ranking_agreement(model, cases: list[dict]) -> dict:
    """Spearman correlation between the learned predictor's and the oracle's cost of the same samples, per task."""
    pred = planning_predictor(model)
    per_task = {}
    for case in cases:
        learned = predict_case(pred, case).cost(case["goals"])
        per_task[case["task"]] = {"spearman": round(spearman(learned, case["oracle_cost"]), 4),
                                  "elite_gain": round(elite_gain(learned, case["oracle_cost"]), 4),
                                  "learned_cost_std": round(float(np.std(learned)), 4), "oracle_cost_std": round(float(np.std(case["oracle_cost"])), 4)}
    mean = {k: round(float(np.mean([v[k] for v in per_task.values()])), 4) if per_task else float("nan") for k in ("spearman", "elite_gain")}
    return {"mean_spearman": mean["spearman"], "mean_elite_gain": mean["elite_gain"], "tasks": per_task,
            "samples": int(len(cases[0]["samples"])) if cases else 0}


def evaluate_predictor(checkpoint: Path, dataset: Path, max_episodes: int = 20, batch: int = 32, proposal: Path | None = None,
                       suite_name: str = "seen", samples: int = 100, ranking_after: int | str = 12, horizon: int = 21) -> dict:
    after = ranking_situation(ranking_after)  # refused before anything is loaded
    model = load_model(checkpoint, PREDICTOR).cpu()  # small batches of small images: the CPU is fine, and inputs live there
    cfg = model.config
    if horizon < 1 or horizon % cfg.action_repeat:
        raise ValueError(f"--horizon must be a positive multiple of the predictor's action_repeat ({cfg.action_repeat}: "
                         f"one predicted frame per {cfg.action_repeat} control steps), got {horizon}")
    open_dataset(dataset)
    ep, which = held_out_episodes(checkpoint, dataset, cfg, max_episodes)
    report = {"checkpoint": str(checkpoint), "dataset": str(dataset), "which": which, "kind": "points" if isinstance(model, PointsModel) else "video",
              "supervision": train_info(checkpoint).get("supervision", "pixels"), "context_frames": cfg.context_frames,
              "action_repeat": cfg.action_repeat}
    if not isinstance(model, PointsModel):
        report.update(transforms=list(cfg.transforms), push=bool(cfg.push))
    if ep is None:
        return {**report, "episodes": 0, "sequences": 0, "per_step": [], "beats_copy_every_step": None}
    if isinstance(model, PointsModel):
        q = points_quality(model, ep)
        report.update(episodes=int(len(ep.starts)), **q, beats_copy_every_step=bool(all(
            r["tracking_px"] < r["tracking_px_copy"] for r in q["per_step"] if r["tracking_px_copy"] > 0)))
    else:
        q = sequence_quality(model, ep, batch)
        report.update(episodes=int(len(ep.starts)), **q, beats_copy_every_step=bool(all(r["psnr"] > r["psnr_copy"] for r in q["per_step"])))
    if proposal is not None:
        from gvf_data.tasks import suite

        tasks = suite(suite_name)
        cases = ranking_samples(proposal, tasks, samples, horizon, after=after)
        start_steps = {c["task"]: c["start_step"] for c in cases}
        report["ranking"] = {**ranking_agreement(model, cases), "after": after, "horizon": horizon, "start_steps": start_steps,
                             "tasks_left_out": [t.name for t in tasks if t.name not in start_steps]}
    return report


def learning_curve(run: Path, dataset: Path, png: Path, proposal: Path | None = None, suite_name: str = "seen",
                   samples: int = 32, max_episodes: int = 20, ranking_after: int | str = 12, horizon: int = 21) -> dict:
    """Tracking error at the last step (ratio to leave-in-place) and ranking agreement of every checkpoint of a run."""
    ckpts = sorted(p for p in (Path(run) / "checkpoints").glob("[0-9]*") if (p / "pretrained_model" / "config.json").exists())
    if not ckpts:
        raise ValueError(f"{run} has no checkpoints (the --out of gvf train predictor)")
    cases = None
    if proposal is not None:
        from gvf_data.tasks import suite

        cases = ranking_samples(proposal, suite(suite_name), samples, horizon, after=ranking_after)
    models = [load_model(ck, PREDICTOR).cpu() for ck in ckpts]
    ep, which = held_out_episodes(run, dataset, models[0].config, max_episodes)  # one run: one config, decoded once
    if ep is None:
        raise ValueError(f"{dataset}: {which}")
    rows = []
    for ck, model in zip(ckpts, models):
        points = isinstance(model, PointsModel)
        q = points_quality(model, ep) if points else sequence_quality(model, ep, image_metrics=False)
        row = {"step": int(ck.name), "tracking_px": q["per_step"][-1]["tracking_px"], "tracking_px_copy": q["per_step"][-1]["tracking_px_copy"],
               "tracking_ratio": q["tracking_ratio_last"]}
        if not points:
            row["action_sensitivity_image"] = q["action_sensitivity"]["image"]
        if cases is not None:
            row["ranking_spearman"] = ranking_agreement(model, cases)["mean_spearman"]
        rows.append(row)
    series = [("tracking error / leave-in-place (last step)", [r["tracking_ratio"] for r in rows], (200, 90, 30))]
    if cases is not None:
        series.append(("ranking agreement with the oracle (Spearman)", [r["ranking_spearman"] for r in rows], (40, 120, 200)))
    line_chart([r["step"] for r in rows], series, png, title=f"{Path(run).name}: training step", guides=(0.0, 0.5, 1.0))
    return {"run": str(run), "dataset": str(dataset), "points": rows}


def line_chart(xs: list, series: list[tuple[str, list, tuple]], path: Path, title: str, guides=(), size=(640, 360)) -> None:
    """A small line chart (cv2, no plotting library in the venv): series of (label, values, BGR colour) over xs."""
    import cv2

    w, h = size
    left, right, top, bottom = 50, 20, 50, 40
    img = np.full((h, w, 3), 255, np.uint8)
    values = [v for _, vs, _ in series for v in vs if np.isfinite(v)] + list(guides)
    lo, hi = min(values), max(values)
    hi = hi if hi > lo else lo + 1
    x0, x1 = min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1
    px = lambda x: int(left + (x - x0) / (x1 - x0) * (w - left - right))
    py = lambda y: int(h - bottom - (y - lo) / (hi - lo) * (h - top - bottom))
    for g in guides:
        cv2.line(img, (left, py(g)), (w - right, py(g)), (200, 200, 200), 1)
        cv2.putText(img, f"{g:g}", (5, py(g) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (90, 90, 90), 1, cv2.LINE_AA)
    for x in xs:
        cv2.putText(img, str(x), (px(x) - 12, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1, cv2.LINE_AA)
    for k, (label, vs, colour) in enumerate(series):
        pts = [(px(x), py(v)) for x, v in zip(xs, vs) if np.isfinite(v)]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
        cv2.putText(img, label, (left, 16 + 15 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
