"""Which path of the points model predicts the pieces to move where they do not: the tool path or the bare fingers.

    .venv/bin/python -m gvf.experiments.false_movers --checkpoint DIR --proposal P [--suite seen] [--after 0]
        [--samples 100] [--out FILE.json]

The samples and their sim-oracle truth are those of `gvf eval predictor --proposal P --ranking-after N`
(pipelines/eval_predictor.ranking_samples). Per task, of the samples that truly move no designated piece by more
than 1 px (most of them from the first frame), the share the model predicts to move one by more than 1 px
(false movers), and of those that truly move one the share it predicts to (hits); each with the whole model, with the
bare fingers switched off (their contact height below the table) and with the tool path switched off (the reflex
never catches a tool). Privileged (the truth is the simulator's): for diagnosis only.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from gvf_data.tasks import suite
from gvf.experiments.ranking_diagnosis import MOVED_PX
from gvf.pipelines.eval_predictor import predict_case, ranking_samples
from gvf.policies.factory import POINTS_PREDICTOR, load_model
from gvf.policies.points import PointsPredictor

PATHS = ("whole", "no_fingers", "no_tool")


def switched(model, path: str, keep: dict) -> None:
    """The model with one path off (in place; `keep` holds the learned values to restore)."""
    with torch.no_grad():
        model.contact_height.copy_(keep["contact_height"])
        model.grab[2].bias.copy_(keep["grab_bias"])
        if path == "no_fingers":
            model.contact_height[1] = -1.0  # the bare fingers' gate shut at every height
        if path == "no_tool":
            model.grab[2].bias.fill_(-50.0)  # the reflex never catches a tool


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--proposal", required=True, type=Path)
    parser.add_argument("--suite", default="seen")
    parser.add_argument("--after", default="0", help="demonstrator steps before the samples (0: the first frame)")
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=21)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    cases = ranking_samples(args.proposal, suite(args.suite), args.samples, args.horizon, after=args.after)
    model = load_model(args.checkpoint, expect=POINTS_PREDICTOR, device="cpu")
    pred = PointsPredictor(model)
    keep = {"contact_height": model.contact_height.detach().clone(), "grab_bias": model.grab[2].bias.detach().clone()}
    rows = {}
    for case in cases:
        start = np.asarray(case["history"][3][-1])  # (D, 2) the designated pixels now
        true_len = np.linalg.norm(case["oracle_points"][:, -1] - start, axis=-1).max(1)  # (M,) the piece that moves most
        moved = true_len > MOVED_PX
        row = {"true_movers": int(moved.sum())}
        for path in PATHS:
            switched(model, path, keep)
            predicted = np.linalg.norm(predict_case(pred, case).points[:, -1] - start, axis=-1).max(1) > MOVED_PX  # (M,)
            row[path] = {"false_movers": round(float(predicted[~moved].mean()), 3) if (~moved).any() else None,
                         "hits": round(float(predicted[moved].mean()), 3) if moved.any() else None}
        rows[case["task"]] = row
        print(case["task"], row, flush=True)
    switched(model, "whole", keep)
    mean = lambda path, key: round(float(np.mean([r[path][key] for r in rows.values() if r[path][key] is not None])), 3)
    report = {"command": shlex.join(["python", "-m", "gvf.experiments.false_movers", *sys.argv[1:]]), "checkpoint": str(args.checkpoint), "proposal": str(args.proposal), "suite": args.suite, "after": args.after,
              "samples": args.samples, "tasks": rows,
              "mean": {path: {"false_movers": mean(path, "false_movers"), "hits": mean(path, "hits")} for path in PATHS},
              "true_movers_per_task": round(float(np.mean([r["true_movers"] for r in rows.values()])), 1)}
    print(json.dumps(report["mean"]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
