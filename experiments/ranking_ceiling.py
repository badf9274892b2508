"""How well could any predictor rank the proposal samples if it knew the pieces only to within a few millimetres?

    .venv/bin/python -m gvf.experiments.ranking_ceiling --proposal P [--sigma-cm 0.5,1] [--trials 2] [--suite seen]
        [--samples 100] [--after 12] [--horizon 21] [--out FILE.json]

The samples and their truth are those `gvf eval predictor --proposal P` ranks (pipelines/eval_predictor.ranking_samples).
For each case the situation is replayed (the same layout, the case's own actions), every designated piece is moved by
Gaussian noise of sigma in x and y, and the simulator predicts the same samples from there: a perfect physics model
with imperfect perception. Its piece motion, applied from the true start, is scored like the learned cost (Spearman
against the truth). At 48 x 64 pixels one pixel is about 1 cm at the table's centre, so sigma = 1 cm is roughly what
a predictor reading the pieces off the image can know; if this ranking fell to the learned predictor's, the pixels
themselves would be the limit. Privileged (the simulator), for diagnosis only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from gvf_data.env import TabletopEnv
from gvf_data.tasks import suite
from gvf.pipelines.eval_predictor import ranking_samples, replay_case, spearman
from gvf.policies.oracle_predictor import SimOraclePredictor
from gvf.policies.prediction import PlanningContext
from gvf.experiments.ranking_diagnosis import case_arguments


def jitter_pieces(env: TabletopEnv, pieces: list[int], sigma: float, rng: np.random.Generator) -> None:
    """Move each object in `pieces` (layout indices) by N(0, sigma) metres in x and y, in place."""
    for k in pieces:
        adr = env.object_qpos_address(k)
        env.data.qpos[adr:adr + 2] += rng.normal(0.0, sigma, 2)
    mujoco.mj_forward(env.model, env.data)


def noisy_costs(oracle: SimOraclePredictor, pieces: list[int], samples: np.ndarray, goals: np.ndarray, sigma: float,
                rng: np.random.Generator) -> np.ndarray:
    """The cost (M,) of `samples` as the oracle predicts it from its env's situation with the pieces jittered by
    sigma (m), their predicted motion applied from their true start. The env is left as it was; one oracle (its
    simulators built once) serves every jitter of a case."""
    env, camera = oracle.real, oracle.camera
    snap = env.snapshot()
    try:
        true_start = camera.project(env.object_centres()[pieces])  # (D, 2)
        jitter_pieces(env, pieces, sigma, rng)
        start = camera.project(env.object_centres()[pieces])
        oracle.set_context(PlanningContext.of_pixels(start))  # snapshots the jittered situation
        pred = oracle.predict(samples, images=False)
    finally:
        env.restore(snap)
    pred.points[:] = pred.points - (start - true_start)[None, None]  # (M, T, D, 2) the motion, from the true start
    return pred.cost(goals)


def ceiling(cases: list[dict], specs: dict, sigmas: list[float], trials: int, seed: int = 1) -> dict:
    """Per task and sigma (cm), the mean Spearman over `trials` jitters of the noisy simulator's cost against the truth."""
    rng, out = np.random.default_rng(seed), {}
    for case in cases:
        task = specs[case["task"]].instance()
        env, oracle = replay_case(task, case), None  # the situation the samples start from
        try:
            oracle = SimOraclePredictor(env)
            out[case["task"]] = {f"{s:g}": round(float(np.mean([spearman(noisy_costs(
                oracle, list(task.designated), case["samples"], case["goals"], s / 100.0, rng), case["oracle_cost"])
                for _ in range(trials)])), 4) for s in sigmas}
        finally:
            if oracle is not None:
                oracle.close()
            env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sigma-cm", default="0.5,1", help="comma-separated noise levels (cm)")
    parser.add_argument("--trials", type=int, default=2)
    args = case_arguments(parser).parse_args()
    try:
        sigmas = [float(s) for s in args.sigma_cm.split(",")]
    except ValueError:
        parser.error(f"--sigma-cm takes comma-separated numbers of cm (e.g. 0.5,1,2), got {args.sigma_cm!r}")
    t0 = time.time()
    specs = {s.name: s for s in suite(args.suite)}
    cases = ranking_samples(args.proposal, list(specs.values()), args.samples, args.horizon, after=args.after, seed=args.seed)
    tasks = ceiling(cases, specs, sigmas, args.trials)
    mean = {f"{s:g}": round(float(np.mean([row[f"{s:g}"] for row in tasks.values()])), 4) for s in sigmas}
    report = {"command": " ".join(["experiments/ranking_ceiling.py", *sys.argv[1:]]), "samples": args.samples,
              "after": args.after, "seed": args.seed, "horizon": args.horizon, "trials": args.trials, "mean_spearman_by_sigma_cm": mean,
              "tasks": tasks, "seconds": round(time.time() - t0, 1)}
    print(json.dumps(report["mean_spearman_by_sigma_cm"]))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
