"""Does a trained video predictor move pixels? The numbers behind docs/experiments/small_preset_results.md.

    .venv/bin/python -m gvf.experiments.predictor_flows --checkpoint CKPT --dataset DIR
        flow magnitude and mask shares on the dataset's first 16 sequences, the flow head's and the mask
        head's weight-gradient norms on that batch, and the share of pixels that change per model step
    .venv/bin/python -m gvf.experiments.predictor_flows --checkpoint CKPT --proposal PROP --task NAME
        the spread of predicted costs over the first replan's proposal samples in that task
    .venv/bin/python -m gvf.experiments.predictor_flows --train STEPS --dataset DIR [--dataset DIR] [--action-repeat K] [--transforms flow]  (its own option; gvf train predictor takes --transform)
        a lean model trained from scratch (batch 16, scheduled sampling, seed 0), motion magnitude every 150 steps
    .venv/bin/python -m gvf.experiments.predictor_flows --hand-candidates --dataset DIR
        how good the robot-aware hand candidates are on real frame pairs one lean step apart: their L1 next to
        the identity's, on the pixels that change and near the hand
    .venv/bin/python -m gvf.experiments.predictor_flows --square
        the moving-square test's model (tiny, cdna,hand) trained 300 steps from seeds 0-3, without and with the
        copy candidates withheld for the first 100 steps: the final image loss next to copying's

The diagnosis of the flow-only predictor (flows ~0.003 px) was made with this script at commit a5532e1,
when the model had one flow head (its --flow-scale option scaled it); today it reports every transformation.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf.pipelines.predictor_data import min_frames, sample_sequences, sequence_batch
from gvf.policies.factory import VIDEO_PREDICTOR, load_model
from gvf.pipelines.training import load_episodes
from gvf.policies.predictor import PredictorConfig, VideoPredictor, ground_truth_probability


def flow_stats(model: VideoPredictor, batch: dict) -> str:
    with torch.no_grad():
        out = model.rollout(batch[IMAGE_KEY], batch[STATE_KEY][:, 0], batch[ACTION_KEY])
    f = out.motion.norm(dim=3)  # (B, T, N, H, W) px
    shares = out.masks.mean(dim=(0, 1, 3, 4)).numpy().round(3)
    return (f"motion per candidate {f.mean(dim=(0, 1, 3, 4)).numpy().round(4)} px; "
            f"mask shares (candidates..., previous, first) {shares}")


def diagnose(checkpoint: Path, datasets: list[Path]) -> None:
    model = load_model(checkpoint, VIDEO_PREDICTOR).cpu()
    ep = load_episodes(tuple(datasets), min_frames(model.config))
    batch = sequence_batch(ep, ep.starts[:16], model.config, "cpu", ep.ends[:16])
    print(flow_stats(model, batch))
    model.train()
    out = model.rollout(batch[IMAGE_KEY], batch[STATE_KEY][:, 0], batch[ACTION_KEY])
    (out.images - batch[IMAGE_KEY][:, 1:]).abs().mean().backward()
    grads = {name: sum(float(p.grad.norm()) for p in t.parameters() if p.grad is not None)
             for name, t in zip(model.config.transforms, model.transforms)}
    print(f"weight-gradient norm of the l1 loss: transformations {grads}, mask head {model.mask_head.weight.grad.norm():.3e}")
    change = (batch[IMAGE_KEY][:, 1:] - batch[IMAGE_KEY][:, :-1]).abs().amax(2)
    print(f"pixels changing by more than 0.1 per model step: {100 * (change > 0.1).float().mean():.2f} %")


def cost_spread(checkpoint: Path, proposal: Path, task_name: str) -> None:
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import get_task
    from gvf.pipelines.evaluate import EvalSetup, Models, get_method

    task = get_task(task_name).instance()
    env = TabletopEnv()
    obs = env.reset(task.layout, task.allowed_region)
    agent = get_method("gvf").build(task, env, np.random.default_rng(0), Models(EvalSetup(proposal=proposal, predictor=checkpoint)))
    agent.frames.append(obs.image)
    agent.states.append(obs.state)
    agent.pixels.append(agent.designated_pixels())
    for i, c in enumerate(agent.replan(obs).costs):
        print(f"{task_name} first replan, iteration {i}: costs {c.min():.3f} .. {c.max():.3f} px (std {c.std():.4f})")
    env.close()


def train_from_scratch(datasets: list[Path], steps: int, action_repeat: int, transforms: tuple[str, ...]) -> None:
    cfg = PredictorConfig.preset("lean", action_repeat=action_repeat, device="cpu", push_to_hub=False, transforms=transforms,
                                 schedule_k=900.0)
    ep = load_episodes(tuple(datasets), min_frames(cfg))
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    model = VideoPredictor(cfg)
    model.set_normalization(ep.stats)
    opt = torch.optim.Adam(model.parameters(), cfg.lr)
    probe = sample_sequences(ep, np.random.default_rng(1), 32, cfg, "cpu")
    t0 = time.time()
    for step in range(1, steps + 1):
        model.train()
        loss, parts = model(sample_sequences(ep, rng, 16, cfg, "cpu"), p_true=ground_truth_probability(step, cfg.schedule_k))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        if step % 150 == 0 or step == steps:
            model.eval()
            print(f"step {step}: image loss {parts['image_loss']:.4f}; {flow_stats(model, probe)} ({time.time() - t0:.0f} s)", flush=True)


def hand_candidates(datasets: list[Path]) -> None:
    from gvf.pipelines.training import images_tensor
    from gvf.policies.transforms import StepFeatures

    cfg = PredictorConfig.preset("lean", device="cpu", push_to_hub=False)
    hand = VideoPredictor(cfg).hand
    k = cfg.action_repeat
    ep = load_episodes(tuple(datasets), k + 1)
    rows = np.concatenate([np.arange(s, e - k, 2) for s, e in zip(ep.starts, ep.ends)])  # frame pairs k steps apart
    before, after = images_tensor(ep.images[rows], "cpu"), images_tensor(ep.images[rows + k], "cpu")
    state, actions = torch.as_tensor(ep.state[rows]), torch.as_tensor(ep.action[rows[:, None] + np.arange(k)])
    with torch.no_grad():
        moved = hand.apply(hand(StepFeatures(None, None, None, state, actions)), before)  # (B, 2, 3, H, W)
        near = (hand.proximity(state[:, :3], hand.commanded(state[:, :3], actions)[0]).amax(1) > 0.3).float()[:, None]  # (B, 1, H, W)
    changed = ((after - before).abs().amax(1, keepdim=True) > 0.1).float()
    for name, cand in (("identity", before), ("hand, fingertip plane", moved[:, 0]), ("hand, table plane", moved[:, 1])):
        err = (cand - after).abs().mean(1, keepdim=True)
        print(f"{name:22s} L1 on changing pixels {float((err * changed).sum() / changed.sum()):.3f}, "
              f"near the hand {float((err * near).sum() / near.sum()):.3f}, everywhere {float(err.mean()):.3f}")
    print(f"{len(rows)} pairs; {100 * float(changed.mean()):.1f} % of pixels change, "
          f"{100 * float((changed * near).sum() / changed.sum()):.0f} % of those near the hand")


def moving_square_batch(n=2, t=5, k=3):
    """Sequences of a bright square moving by its action (pixels per model step), and the matching actions."""
    images = torch.zeros(n, t, 3, 48, 64)
    actions = torch.zeros(n, (t - 1) * k, 4)
    for i, (vx, vy) in enumerate([(3, 0), (-2, 2)][:n]):
        for s in range(t):
            x, y = 20 + vx * s, 16 + vy * s
            images[i, s, :, y:y + 8, x:x + 8] = torch.tensor([0.9, 0.6, 0.2])[:, None, None]
        actions[i, :, 0], actions[i, :, 1] = vx / 30, vy / 30
    state = torch.zeros(n, t, 5)
    state[..., 0], state[..., 2] = 0.6, 0.15  # the hand far out of view: its transformation and prior stay off the square
    return {IMAGE_KEY: images, "observation.state": state, "action": actions}


def square(steps: int = 300, warmup: int = 100) -> None:
    batch = moving_square_batch()
    copy = (batch[IMAGE_KEY][:, 1:] - batch[IMAGE_KEY][:, 1:2]).abs().mean().item()
    for withheld in (0, warmup):
        for seed in range(4):
            torch.manual_seed(seed)
            model = VideoPredictor(PredictorConfig.preset("tiny", ngf=8, transforms=("cdna", "hand"), push=False, device="cpu", push_to_hub=False))
            opt = torch.optim.Adam(model.parameters(), lr=3e-3)
            for step in range(steps):
                loss, parts = model(batch, p_true=0.0, withhold_copies=step < withheld)
                opt.zero_grad()
                loss.backward()
                opt.step()
            print(f"copies withheld for {withheld:3d} steps, seed {seed}: image loss {parts['image_loss']:.4f} (copying {copy:.4f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--dataset", type=Path, action="append", default=[])
    parser.add_argument("--proposal", type=Path)
    parser.add_argument("--task")
    parser.add_argument("--train", type=int, default=0, help="train a lean model from scratch for this many steps")
    parser.add_argument("--action-repeat", type=int, default=3)
    parser.add_argument("--transforms", default="flow", help="comma-separated (policies/transforms.TRANSFORMS)")
    parser.add_argument("--hand-candidates", action="store_true", help="score the hand candidates on --dataset frame pairs")
    parser.add_argument("--square", action="store_true", help="the moving square, without and with the warm-up")
    args = parser.parse_args()
    if args.square:
        square()
    elif args.hand_candidates:
        if not args.dataset:
            parser.error("--hand-candidates needs --dataset")
        hand_candidates(args.dataset)
    elif args.train:
        if not args.dataset:
            parser.error("--train needs --dataset")
        train_from_scratch(args.dataset, args.train, args.action_repeat, tuple(args.transforms.split(",")))
    elif args.checkpoint and args.task and args.proposal:
        cost_spread(args.checkpoint, args.proposal, args.task)
    elif args.checkpoint and args.dataset:
        diagnose(args.checkpoint, args.dataset)
    else:
        parser.error("give --checkpoint with --dataset or with --proposal and --task, or --train STEPS with --dataset")


if __name__ == "__main__":
    main()
