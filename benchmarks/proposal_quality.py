"""Quality of a trained proposal model, for diagnosis (privileged: nothing here is a method).

    .venv/bin/python benchmarks/proposal_quality.py --policy OUT [--compare OUT1] [--samples 16] [--suite seen]
        [--temperature 1.0] [--out FILE.json]

- held-out NLL of --policy next to --compare (e.g. the 1-component model trained the same way);
- open loop: for each task of the suite, M sequences of the task's step budget are sampled from the first
  frame and each is played in the simulator: how often the tool gets grasped, and the mean final distance
  when the best of the M is picked by privileged cost (an oracle ranking: the planner's upper bound when
  it has a perfect predictor and only the proposal's samples).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from gvf_data.env import TabletopEnv
from gvf_data.tasks import evaluate, suite
from pipelines.train_proposal import load_policy
from policies.proposal import observation_batch


def oracle_best_of_m(policy, task, samples: int, seed: int, env: TabletopEnv, temperature: float = 1.0) -> dict:
    obs = env.reset(task.layout, task.allowed_region)
    seqs = policy.sample(observation_batch(obs.image, obs.state), samples, horizon=task.steps, temperature=temperature,
                         generator=torch.Generator().manual_seed(seed))[0].numpy()
    results = []
    for seq in seqs:  # (T, A) each, played open loop
        env.reset(task.layout, task.allowed_region)
        for action in seq:
            env.step(action)
        grasped = env.ever_lifted is not None and task.layout.objects[env.ever_lifted].spec.kind == "tool"
        results.append({**evaluate(env.object_positions(), task), "tool_grasped": grasped})
    best = min(results, key=lambda r: r["mean_distance_cm"])
    return {"best_distance_cm": best["mean_distance_cm"], "best_success": best["success"],
            "grasp_rate": float(np.mean([r["tool_grasped"] for r in results])),
            "mean_distance_cm": float(np.mean([r["mean_distance_cm"] for r in results]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True)
    parser.add_argument("--compare", default=None)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--suite", default="seen")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--temperature", type=float, default=1.0, help="the proposal's sampling temperature")
    parser.add_argument("--out", default=None, help="also write the report here")
    args = parser.parse_args()
    t0 = time.time()
    report = {"command": " ".join(["benchmarks/proposal_quality.py", *sys.argv[1:]]), "policy": args.policy,
              "samples": args.samples, "suite": args.suite, "temperature": args.temperature}
    for key, path in (("policy", args.policy), ("compare", args.compare)):
        if path:
            info = json.loads(open(os.path.join(path, "train_info.json")).read())
            report[f"{key}_val_nll"] = info["val_nll"]
            report[f"{key}_components"] = info["num_components"]
    policy = load_policy(args.policy)
    env = TabletopEnv()
    rows = []
    for k, spec in enumerate(suite(args.suite)):
        task = spec.instance()
        if not task.use_tool:
            continue
        rows.append({"task": spec.name, **oracle_best_of_m(policy, task, args.samples, args.seed + k, env, args.temperature)})
    env.close()
    report["tasks"] = rows
    report["grasp_rate"] = round(float(np.mean([r["grasp_rate"] for r in rows])), 3)
    report["oracle_best_of_m_distance_cm"] = round(float(np.mean([r["best_distance_cm"] for r in rows])), 2)
    report["oracle_best_of_m_success"] = round(float(np.mean([r["best_success"] for r in rows])), 3)
    report["mean_sample_distance_cm"] = round(float(np.mean([r["mean_distance_cm"] for r in rows])), 2)
    report["seconds"] = round(time.time() - t0, 1)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
