"""Time of one CEM replan with each predictor preset, next to this machine's convolution throughput, in one run.

    .venv/bin/python benchmarks/plan.py [--samples 100] [--horizon 21] [--iterations 3] [--presets paper,lean,tiny,points]
        (a preset may name transformations: --presets lean,lean:cdna+hand; `points` is the points predictor)

For each preset: one full replan through the real code path (policies.cem.plan over LearnedPredictor with
the equation-9 pixel cost; untrained weights cost the same as trained ones), the FLOPs it spends (counted
from the layers), and the GFLOP/s it achieves. The reference is a plain 3x3 convolution (batch 100,
64 -> 64 channels at 24x32) timed in the same process, so the ratio says how close the predictor gets
to what the CPU can do on convolutions. The sim oracle's cost per predicted step is measured too.
Writes benchmarks/results/plan.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.scene import SceneConfig
from gvf_data.tasks import get_task
from gvf.policies.cem import CEMConfig, plan
from gvf.policies.prediction import PlanningContext
from gvf.policies.mpc import LearnedPredictor
from gvf.policies.oracle_predictor import SimOraclePredictor
from gvf.policies.points import PointsConfig, PointsModel, PointsPredictor
from gvf.policies.predictor import PredictorConfig, VideoPredictor, step_flops


def conv_throughput(repeats: int = 10) -> float:
    """GFLOP/s of a 3x3, 64 -> 64 channel convolution on a batch of 100 24x32 maps."""
    x, conv = torch.rand(100, 64, 24, 32), torch.nn.Conv2d(64, 64, 3, padding=1)
    flops = 2 * conv.weight.numel() * 24 * 32 * 100
    with torch.no_grad():
        conv(x)
        t0 = time.perf_counter()
        for _ in range(repeats):
            conv(x)
    return flops * repeats / (time.perf_counter() - t0) / 1e9


def time_replan(pred, cem: CEMConfig, rng: np.random.Generator) -> float:
    """Seconds of one replan (after a warm-up) with `pred` set in a situation with one designated pixel."""
    cost = lambda seqs: pred.predict(seqs, images=False).cost(np.array([[40.0, 10.0]]))
    plan(cost, CEMConfig(samples=4, horizon=cem.horizon, iterations=1, elites=2, action_repeat=cem.action_repeat), rng)  # warm-up
    t0 = time.perf_counter()
    plan(cost, cem, rng)
    return time.perf_counter() - t0


def points_replan_seconds(cem: CEMConfig) -> dict:
    """One replan with the points predictor (policies/points.py), untrained: it costs what a trained one costs."""
    pred = PointsPredictor(PointsModel(PointsConfig(device="cpu", push_to_hub=False)))
    rng = np.random.default_rng(0)
    frames = (rng.random((1, 48, 64, 3)) * 255).astype(np.uint8)
    pred.set_context(PlanningContext(frames, np.array([0.0, 0.0, 0.05, 0.0, 0.09], np.float32), np.zeros((0, 4), np.float32),
                                     np.array([[30.0, 20.0]]), np.array([[30.0, 20.0]])))
    return {"preset": "points", "seconds_per_replan": round(time_replan(pred, cem, rng), 3),
            "parameters": sum(p.numel() for p in pred.model.parameters())}


def replan_seconds(spec: str, cem: CEMConfig) -> dict:
    """spec: a preset name, optionally with transformations as the predictor benchmark names them (lean:cdna+hand,
    lean:hand+push): without `push` the contact prior is off; `points`: the points predictor."""
    from gvf.experiments.predictor_transforms import parse_variant  # the variants' grammar: one for both scripts

    if spec == "points":
        return points_replan_seconds(cem)
    preset, _, variant = spec.partition(":")
    extra = {}
    if variant:
        transforms, push, _ = parse_variant(variant)
        extra = {"transforms": transforms, "push": push}
    cfg = PredictorConfig.preset(preset, device="cpu", push_to_hub=False, **extra)
    pred = LearnedPredictor(VideoPredictor(cfg))
    rng = np.random.default_rng(0)
    frames = (rng.random((cfg.context_frames, 48, 64, 3)) * 255).astype(np.uint8)
    pred.set_context(PlanningContext(frames, np.zeros(5, np.float32), np.zeros(((cfg.context_frames - 1) * cfg.action_repeat, 4), np.float32),
                                     np.array([[30.0, 20.0]]), np.array([[30.0, 20.0]])))
    seconds = time_replan(pred, cem, rng)
    steps = cfg.context_frames - 1 + -(-cem.horizon // cfg.action_repeat)  # model steps per sequence, context included
    flops = step_flops(cfg) * steps * cem.samples * cem.iterations
    return {"preset": spec, "transforms": list(cfg.transforms), "push": cfg.push, "seconds_per_replan": round(seconds, 2), "mflop_per_frame": round(step_flops(cfg) / 1e6, 1),
            "frames_per_replan": steps * cem.samples * cem.iterations, "gflop_per_replan": round(flops / 1e9, 1),
            "gflops_per_s": round(flops / seconds / 1e9, 1), "parameters": sum(p.numel() for p in pred.model.parameters())}


def oracle_ms_per_step(samples: int = 20, horizon: int = 21, workers: int = 1, images: bool = True, sleep: bool = True,
                       lead_in: int = 0) -> float:
    """The sim oracle's cost per predicted control step: one worker rendering (as before), or `workers` threads
    predicting only where the designated points go (what planning needs); `sleep`: MuJoCo's sleeping of bodies
    at rest (SceneConfig.sleep, on by default). `lead_in`: the scripted demonstrator plays that many steps first,
    so the replan starts where a run's later replans do: the tool in the hand, down among the pieces (at the first
    frame the hand is above the table and the pile asleep, which costs far less)."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    task = get_task("seen_sweep_t_rake").instance()
    env = TabletopEnv(EnvConfig(scene=SceneConfig(sleep=sleep)))
    obs = env.reset(task.layout, task.allowed_region)
    demo = ScriptedDemonstrator(task, env, np.random.default_rng(0))
    for _ in range(lead_in):
        obs = env.step(demo.act(obs))
    oracle = SimOraclePredictor(env, workers=workers)
    oracle.set_context(PlanningContext.of_pixels(oracle.camera.project(env.object_centres()[list(task.designated)])))
    actions = np.random.default_rng(0).normal(0, 0.02, (samples, horizon, 4))
    t0 = time.perf_counter()
    oracle.predict(actions, images=images)
    ms = 1e3 * (time.perf_counter() - t0) / (samples * horizon)
    oracle.close()
    env.close()
    return ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--horizon", type=int, default=21)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--presets", default="paper,lean,tiny", help="presets, each optionally :TRANSFORMS[+push]")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/plan.json"))
    parser.add_argument("--lead-in", type=int, default=27,
                        help="the oracle timed again after the scripted demonstrator's first N steps (27: it has carried the "
                             "tool over and put it down in the pile, which it starts to sweep)")
    args = parser.parse_args()
    cem = CEMConfig(samples=args.samples, horizon=args.horizon, iterations=args.iterations, action_repeat=3)
    reference = conv_throughput()
    rows = []
    for preset in [p for p in args.presets.split(",") if p]:  # --presets "" times the oracle alone
        row = replan_seconds(preset, cem)
        rows.append(row)
        if "gflops_per_s" not in row:  # the points predictor: no convolutions over frames to count
            print(f"{preset:16s} {row['seconds_per_replan']:7.3f} s per replan  {row['parameters']} parameters")
            continue
        row["share_of_conv_throughput"] = round(row["gflops_per_s"] / reference, 3)
        print(f"{preset:16s} {row['seconds_per_replan']:7.2f} s per replan  {row['mflop_per_frame']:7.1f} MFLOP/frame  "
              f"{row['gflops_per_s']:6.1f} GFLOP/s ({row['share_of_conv_throughput']:.0%} of the conv reference)")
    per_replan = args.samples * args.horizon * args.iterations / 1e3
    threads = os.cpu_count() or 1
    # The oracle side by side: as it was (one simulator rendering, no sleeping), cost-only on every core without
    # sleeping, and cost-only with sleeping (the default): M = --samples rollouts of --horizon steps each.
    oracle = {"rendering_one_thread_no_sleep": oracle_ms_per_step(args.samples, args.horizon, sleep=False),
              "cost_only_no_sleep": oracle_ms_per_step(args.samples, args.horizon, workers=threads, images=False, sleep=False),
              "cost_only": oracle_ms_per_step(args.samples, args.horizon, workers=threads, images=False),
              f"cost_only_after_{args.lead_in}_demo_steps": oracle_ms_per_step(args.samples, args.horizon, workers=threads,
                                                                                images=False, lead_in=args.lead_in)}
    for name, ms in oracle.items():
        where = "1 thread" if name.startswith("rendering") else f"{threads} threads"
        print(f"sim oracle {name:30s} {ms:.2f} ms per predicted step = {ms * per_replan:5.1f} s per replan ({where})")
    print(f"reference conv {reference:.1f} GFLOP/s")
    result = {"cem": {"samples": args.samples, "horizon": args.horizon, "iterations": args.iterations},
              "torch_threads": torch.get_num_threads(), "conv_reference_gflops_per_s": round(reference, 1), "presets": rows,
              "oracle_threads": threads, "oracle_ms_per_step": {k: round(v, 3) for k, v in oracle.items()},
              "oracle_seconds_per_replan": {k: round(v * per_replan, 1) for k, v in oracle.items()},
              "oracle_speedup_over_before": round(oracle["rendering_one_thread_no_sleep"] / oracle["cost_only"], 2)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
