"""Quality of a trained proposal model, for diagnosis (privileged: nothing here is a method).

    .venv/bin/python benchmarks/proposal_quality.py --policy OUT [--compare OUT1] [--samples 16] [--suite seen]
        [--temperature 1.0] [--out FILE.json]

- held-out NLL of --policy next to --compare (e.g. the 1-component model trained the same way);
- open loop: for each task of the suite, M sequences of the task's step budget are sampled from the first
  frame and each is played in the simulator: how often the tool gets grasped, and the mean final distance
  when the best of the M is picked by privileged cost (an oracle ranking: the planner's upper bound when
  it has a perfect predictor and only the proposal's samples).
- where grasps fail: at each sample's first descent (the step the reflex closes) the fingertips' distance
  across the handle's axis, how far past the handle's ends along it, and the yaw off the axis (mod 180 deg);
  the same for the scripted demonstrator on the same tasks as the reference (`--demos N`, 0 to skip).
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
from gvf.policies.factory import PROPOSERS, load_model
from gvf.policies.proposal import observation_batch


def handle_frame(env: TabletopEnv, task) -> tuple[int, np.ndarray, np.ndarray, float]:
    """The first tool's layout index, its handle's centre and unit axis in the world plane, and half-length."""
    k = next(i for i, o in enumerate(task.layout.objects) if o.spec.kind == "tool")
    tool = task.layout.objects[k].spec
    handle = tool.parts[tool.handle]
    axis = tool.handle_axis()[:2]
    axis = axis / np.linalg.norm(axis)
    half = float(handle.half_extent()[:2] @ np.abs(axis))
    pos, rot, _ = env.body_pose(k)
    return k, pos[:2] + rot[:2, :2] @ np.asarray(handle.pos[:2]), rot[:2, :2] @ axis, half


def descent_errors(env: TabletopEnv, task, state: np.ndarray) -> dict:
    """Fingertips (state x, y, yaw) against the tool's handle at the moment the reflex closed."""
    _, centre, axis, half = handle_frame(env, task)
    rel = state[:2] - centre
    along, across = float(rel @ axis), float(rel @ np.array([-axis[1], axis[0]]))
    yaw_off = (state[3] - np.arctan2(axis[1], axis[0])) % np.pi
    return {"across_cm": 100 * abs(across), "past_end_cm": 100 * max(0.0, abs(along) - half),
            "yaw_off_deg": float(np.degrees(min(yaw_off, np.pi - yaw_off)))}


def play(env: TabletopEnv, task, act) -> dict:
    """Play `act(obs, t)` for the task's budget; what happened, with the descent errors at the first close."""
    obs = env.reset(task.layout, task.allowed_region)
    descent = None
    for t in range(task.steps):
        obs = env.step(act(obs, t))
        if descent is None and env.reflex_closed:
            descent = {"step": t, **descent_errors(env, task, obs.state)}
    return {**evaluate(env.object_positions(), task), "tool_grasped": env.tool_lifted, "descent": descent}


def descent_summary(results: list[dict]) -> dict:
    """Medians of the descent errors over the samples that descended, and how many did."""
    ds = [r["descent"] for r in results if r["descent"] is not None]
    out = {"descended": round(len(ds) / max(1, len(results)), 3)}
    for key in ("step", "across_cm", "past_end_cm", "yaw_off_deg"):
        out[key] = round(float(np.median([d[key] for d in ds])), 2) if ds else None
    return out


def demo_reference(task, env: TabletopEnv, demos: int, seed: int) -> dict:
    """The scripted demonstrator on the task: its grasps and descent errors (the tolerance that worked)."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    results = []
    for j in range(demos):  # the demonstrator reads the env only when it acts: play's reset comes first
        demo = ScriptedDemonstrator(task, env, np.random.default_rng(seed * 1000 + j))
        results.append(play(env, task, lambda obs, t: demo.act(obs)))
    return {"grasp_rate": float(np.mean([r["tool_grasped"] for r in results])), **descent_summary(results)}


def oracle_best_of_m(policy, task, samples: int, seed: int, env: TabletopEnv, temperature: float = 1.0) -> dict:
    obs = env.reset(task.layout, task.allowed_region)
    seqs = policy.sample(observation_batch(obs.image, obs.state), samples, horizon=task.steps, temperature=temperature,
                         generator=torch.Generator().manual_seed(seed))[0].numpy()
    results = [play(env, task, lambda obs, t: seq[t]) for seq in seqs]  # (T, A) each, played open loop
    best = min(results, key=lambda r: r["mean_distance_cm"])
    return {"best_distance_cm": best["mean_distance_cm"], "best_success": best["success"],
            "grasp_rate": float(np.mean([r["tool_grasped"] for r in results])),
            "mean_distance_cm": float(np.mean([r["mean_distance_cm"] for r in results])),
            "descent": descent_summary(results),
            "descent_grasped": descent_summary([r for r in results if r["tool_grasped"]])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True)
    parser.add_argument("--compare", default=None)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--suite", default="seen")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--temperature", type=float, default=1.0, help="the proposal's sampling temperature")
    parser.add_argument("--out", default=None, help="also write the report here")
    parser.add_argument("--demos", type=int, default=4, help="scripted demos per task for the descent reference (0: none)")
    args = parser.parse_args()
    t0 = time.time()
    report = {"command": " ".join(["benchmarks/proposal_quality.py", *sys.argv[1:]]), "policy": args.policy,
              "samples": args.samples, "suite": args.suite, "temperature": args.temperature}
    for key, path in (("policy", args.policy), ("compare", args.compare)):
        if path:
            info = json.loads(open(os.path.join(path, "train_info.json")).read())
            report[f"{key}_val_nll"] = info["val_nll"]
            report[f"{key}_components"] = info["num_components"]
    policy = load_model(args.policy, PROPOSERS)
    env = TabletopEnv()
    rows = []
    for k, spec in enumerate(suite(args.suite)):
        task = spec.instance()
        if not task.use_tool:
            continue
        row = {"task": spec.name, **oracle_best_of_m(policy, task, args.samples, args.seed + k, env, args.temperature)}
        if args.demos:
            row["demo"] = demo_reference(task, env, args.demos, args.seed + k)
        rows.append(row)
    env.close()
    report["tasks"] = rows
    report["grasp_rate"] = round(float(np.mean([r["grasp_rate"] for r in rows])), 3)
    report["oracle_best_of_m_distance_cm"] = round(float(np.mean([r["best_distance_cm"] for r in rows])), 2)
    report["oracle_best_of_m_success"] = round(float(np.mean([r["best_success"] for r in rows])), 3)
    report["mean_sample_distance_cm"] = round(float(np.mean([r["mean_distance_cm"] for r in rows])), 2)
    for key in ("across_cm", "past_end_cm", "yaw_off_deg", "descended"):
        report[f"descent_{key}"] = round(float(np.median([r["descent"][key] for r in rows if r["descent"][key] is not None])), 2)
        if args.demos:
            report[f"demo_descent_{key}"] = round(float(np.median([r["demo"][key] for r in rows if r["demo"][key] is not None])), 2)
    report["seconds"] = round(time.time() - t0, 1)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
