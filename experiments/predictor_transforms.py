"""Which transformation learns motion here? Each variant trained the same short way, scored in the planner's currency.

    .venv/bin/python -m gvf.experiments.predictor_transforms --dataset DIR [--dataset DIR:W ...] --eval DIR --out DIR
        [--steps 300] [--variants flow,cdna,hand+push,cdna+hand+track] [--proposal DIR] [--workers 2]

A variant names transformations joined by `+`, then optionally `push` (the contact prior of the hand's table
candidate) and `track` (the optional privileged tracked-point supervision of items, reported apart). Every
variant is a real `gvf train predictor` run (lean preset, the default recipe for its model: copies withheld for
the first quarter unless it has the contact prior, scheduled sampling scaled to the run). Each is then scored on
the `--eval` dataset (episodes it did not train on): designated-pixel tracking error of the pieces at the last
predicted step against leaving them in place, how far a piece that stays put is predicted to drift, action
sensitivity, the cost per predicted frame (ms at batch 100, as `gvf train predictor` measured it while training
ran beside it) and, with `--proposal`, ranking agreement with the sim oracle on the seen suite (50 samples per
task). Finished runs are reused, so an interrupted benchmark resumes; results go to OUT/transforms.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

GVF = str(Path(sys.executable).with_name("gvf"))


def parse_variant(variant: str) -> tuple[tuple[str, ...], bool, bool]:
    """'cdna+hand+push+track' -> (transformations, contact prior, tracked-point supervision)."""
    parts = variant.split("+")
    return tuple(p for p in parts if p not in ("push", "track")), "push" in parts, "track" in parts


def train(variant: str, datasets: list[str], out: Path, steps: int) -> Path:
    run = out / variant.replace("+", "_")
    if (run / "train_info.json").exists():
        return run
    transforms, push, track = parse_variant(variant)
    cmd = [GVF, "train", "predictor", *[a for d in datasets for a in ("--dataset", d)], "--out", str(run), "--steps", str(steps),
           "--save-every", str(max(steps // 4, 1)), "--transform", ",".join(transforms),
           "--push" if push else "--no-push", "--track-weight", "1.0" if track else "0", "--json"]
    if (run / "checkpoints").exists():
        cmd.append("--resume")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # two runs side by side: one thread each
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return run


def score(run: Path, eval_root: Path, cases: list | None) -> dict:
    from gvf.pipelines.eval_predictor import held_out_episodes, ranking_agreement, sequence_quality, train_info
    from gvf.policies.factory import VIDEO_PREDICTOR, load_model

    model = load_model(run, VIDEO_PREDICTOR).cpu()
    ep, _ = held_out_episodes(run, eval_root, model.config, 40)
    q = sequence_quality(model, ep, image_metrics=False)
    info = train_info(run)
    last = q["per_step"][-1]
    return {"transforms": list(model.config.transforms), "supervision": info.get("supervision"), "steps": info.get("steps"),
            "tracking_px_last": last["tracking_px"], "leave_in_place_px_last": last["tracking_px_copy"],
            "tracking_ratio_last": q["tracking_ratio_last"], "still_point_drift_px_last": last["still_point_drift_px"],
            "action_sensitivity": q["action_sensitivity"],
            "ms_per_frame_batch100": info["speed"]["ms_per_frame"], "sequences": q["sequences"],
            "warmup_steps": info.get("warmup_steps"), "push": bool(model.config.push),
            "ranking_spearman": ranking_agreement(model, cases)["mean_spearman"] if cases else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", action="append", required=True)
    parser.add_argument("--eval", type=Path, required=True, help="episodes none of the runs trained on")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--variants", default="flow,flow_coarse,cdna,hand,cdna+hand,hand+push")
    parser.add_argument("--proposal", type=Path, help="a proposal model: also score ranking agreement on the seen suite")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    variants = args.variants.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(args.workers) as pool:
        runs = list(pool.map(lambda v: train(v, args.dataset, args.out, args.steps), variants))
    cases = None
    if args.proposal is not None:
        from gvf_data.tasks import suite
        from gvf.pipelines.eval_predictor import ranking_samples

        cases = ranking_samples(args.proposal, suite("seen"), 50, 21)
    rows = {v: score(r, args.eval, cases) for v, r in zip(variants, runs)}
    result = {"command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]), "steps": args.steps, "variants": rows}
    (args.out / "transforms.json").write_text(json.dumps(result, indent=2))
    lines = [f"{args.steps} training steps each (lean preset, batch 16), scored on {args.eval.name}", "",
             "| transformations | contact prior | supervision | tracking error, last step (px) | leave in place (px) | ratio | "
             "still piece's drift (px) | action sensitivity (image / point px) | ranking agreement (Spearman) | ms per frame at batch 100 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for v, r in rows.items():
        s = r["action_sensitivity"]
        rank = "-" if r["ranking_spearman"] is None else f"{r['ranking_spearman']:.2f}"
        lines.append(f"| {'+'.join(r['transforms'])} | {'yes' if r['push'] else 'no'} | {r['supervision']} | {r['tracking_px_last']:.2f} | "
                     f"{r['leave_in_place_px_last']:.2f} | {r['tracking_ratio_last']:.2f} | {r['still_point_drift_px_last']:.2f} | "
                     f"{s['image']:.4f} / {s['point_px']:.2f} | {rank} | {r['ms_per_frame_batch100']:.2f} |")
    (args.out / "transforms.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
