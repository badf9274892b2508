"""Why a learned predictor ranks proposal samples the way it does: its predicted piece motion against the truth's.

    .venv/bin/python -m gvf.experiments.ranking_diagnosis --checkpoint DIR [--checkpoint DIR2 ...] --proposal P
        [--suite seen] [--samples 100] [--after 12] [--horizon 21] [--out FILE.json]

The samples and their sim-oracle truth are those of `gvf eval predictor --proposal P` (pipelines/eval_predictor
.ranking_samples: M proposal samples per task from the situation after N demonstrator steps), drawn once and shared
by every checkpoint. Per task and checkpoint, besides the Spearman and elite gain of the cost:
- moved: the share of samples that really move a designated piece (more than 1 px by the last predicted step);
- detection AUC: how well the predicted displacement of the pieces (px, summed over them) tells the samples that
  move a piece from those that do not (0.5: chance), i.e. whether contact is predicted where it happens;
- false motion: the mean predicted displacement of the samples that move nothing (px; 0 is right), measured from the
  centre of the pixel each map starts on;
- magnitude: Spearman of predicted against true displacement over the samples that move a piece;
- direction: the mean cosine between predicted and true displacement of the pieces that move more than 1 px;
- Spearman of the cost over the moving samples alone;
- the Spearman the cost would have if the samples that move nothing were predicted exactly alike (their learned cost
  replaced by its median): what removing the false motion alone would be worth.
All privileged (the truth comes from the simulator): for diagnosis only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from gvf_data.tasks import suite
from gvf.pipelines.eval_predictor import elite_gain, predict_case, ranking_samples, spearman
from gvf.policies.factory import VIDEO_PREDICTOR, load_model
from gvf.policies.mpc import LearnedPredictor
from gvf.policies.warp import expected_pixels, point_pixels

MOVED_PX = 1.0  # a piece 'moves' when the truth puts it more than this far from its start by the last step


def auc(score: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of `score` for the boolean labels (ties count half); None with one class only."""
    pos, neg = score[positive], score[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return None
    greater = (pos[:, None] > neg[None]).mean() + 0.5 * (pos[:, None] == neg[None]).mean()
    return float(greater)


@torch.no_grad()
def diagnose(pred: LearnedPredictor, case: dict) -> dict:
    out = predict_case(pred, case)
    learned_cost = out.cost(case["goals"])
    learned = expected_pixels(torch.as_tensor(out.pixel_maps)).numpy()  # (M, T', D, 2)
    truth = case["oracle_points"]  # (M, T', D, 2)
    start = np.asarray(case["history"][3][-1])  # (D, 2) the designated pixels now
    # the learned maps start one-hot on the pixel each point falls in, so at that pixel's centre: their motion is
    # measured from there (from the exact point, a map that stays put 'moved' 1.4 px summed over a pile)
    h, w = np.asarray(out.pixel_maps).shape[-2:]
    origin = point_pixels(start, h, w) + 0.5
    true_move, pred_move = truth[:, -1] - start, learned[:, -1] - origin  # (M, D, 2)
    true_len, pred_len = np.linalg.norm(true_move, axis=-1), np.linalg.norm(pred_move, axis=-1)  # (M, D)
    moved = true_len.max(axis=1) > MOVED_PX  # (M,)
    moving_pieces = true_len > MOVED_PX  # (M, D)
    cos = (true_move * pred_move).sum(-1) / np.maximum(true_len * pred_len, 1e-9)
    row = {"spearman": spearman(learned_cost, case["oracle_cost"]), "elite_gain": elite_gain(learned_cost, case["oracle_cost"]),
           "moved": float(moved.mean()), "detection_auc": auc(pred_len.sum(1), moved),
           "false_motion_px": float(pred_len.sum(1)[~moved].mean()) if (~moved).any() else None,
           "true_motion_px": float(true_len.sum(1)[moved].mean()) if moved.any() else None,
           "predicted_motion_px": float(pred_len.sum(1)[moved].mean()) if moved.any() else None,
           "magnitude_spearman": spearman(pred_len.sum(1)[moved], true_len.sum(1)[moved]) if moved.sum() > 2 else None,
           "direction_cosine": float(cos[moving_pieces].mean()) if moving_pieces.any() else None,
           "moving_spearman": spearman(learned_cost[moved], case["oracle_cost"][moved]) if moved.sum() > 2 else None,
           "spearman_still_exact": spearman(np.where(moved, learned_cost, np.median(learned_cost[~moved])), case["oracle_cost"])
           if (~moved).any() else None}
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}


def summary(rows: dict[str, dict]) -> dict:
    keys = next(iter(rows.values())).keys()
    return {k: round(float(np.mean([r[k] for r in rows.values() if r[k] is not None and np.isfinite(r[k])])), 4) for k in keys}


def case_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options that choose the ranking cases (ranking_samples), shared by the benchmarks that score them."""
    parser.add_argument("--proposal", required=True, type=Path)
    parser.add_argument("--suite", default="seen")
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--after", default="12", help="demonstrator steps before the samples (or 'grasp')")
    parser.add_argument("--horizon", type=int, default=21)
    parser.add_argument("--seed", type=int, default=0, help="seeds the demonstrator's steps and the proposal's samples "
                        "(0: those of gvf eval predictor)")
    parser.add_argument("--out", type=Path, default=None)
    return parser


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", required=True, type=Path)
    args = case_arguments(parser).parse_args()
    t0 = time.time()
    cases = ranking_samples(args.proposal, suite(args.suite), args.samples, args.horizon, after=args.after, seed=args.seed)
    report = {"command": " ".join(["experiments/ranking_diagnosis.py", *sys.argv[1:]]), "samples": args.samples,
              "after": args.after, "seed": args.seed, "horizon": args.horizon, "moved_px": MOVED_PX, "models": {}}
    for path in args.checkpoint:
        pred = LearnedPredictor(load_model(path, VIDEO_PREDICTOR).cpu().eval())
        rows = {case["task"]: diagnose(pred, case) for case in cases}
        report["models"][str(path)] = {"mean": summary(rows), "tasks": rows}
        print(path, json.dumps(report["models"][str(path)]["mean"]), flush=True)
    report["seconds"] = round(time.time() - t0, 1)
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
