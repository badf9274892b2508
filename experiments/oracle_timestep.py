"""What a cheaper simulation buys the sim oracle: a replan's rollouts timed and ranked against the world's own physics.

    .venv/bin/python -m gvf.experiments.oracle_timestep --proposal P [--suite all] [--after 12] [--out FILE.json]

The cases are those `gvf eval predictor --proposal P` ranks (pipelines/eval_predictor.ranking_samples): per task, the
situation after `--after` steps of the scripted demonstrator (12: the tool in hand near the pieces), M = 100 proposal
samples of H = 21 steps from there, and their cost as the exact oracle predicts it (the truth). Each variant predicts
the same samples from the same situation with other physics in its rollouts: a coarser physics step (what
`gvf eval --oracle-timestep` sets) or the constraint solver capped (MuJoCo's `iterations`, `ls_iterations`; diagnosis
only, no option sets them). Per variant and task: the wall time against the exact oracle's in the same run (2 worker
threads, as `gvf eval`), the Spearman of its costs against the truth, how many of its 10 best samples (the elites) are
the truth's, and the regret of trusting it: the chosen sample's true cost over the truth's best, in pixels a step and a
designated piece. Privileged (the simulator), for diagnosis.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time

import numpy as np

from gvf_data.dataset import write_atomic
from gvf_data.env import TabletopEnv
from gvf_data.tasks import suite
from gvf.pipelines.eval_predictor import ranking_samples, replay_case, spearman
from gvf.policies.oracle_predictor import SimOraclePredictor
from gvf.policies.prediction import PlanningContext
from gvf.experiments.ranking_diagnosis import case_arguments

VARIANTS = {"exact": {}, "timestep 0.004": {"timestep": 0.004}, "timestep 0.005": {"timestep": 0.005},
            "timestep 0.008": {"timestep": 0.008}, "timestep 0.01": {"timestep": 0.01},
            "solver iterations 5": {"iterations": 5}, "line-search iterations 10": {"ls_iterations": 10}}
ELITES = 10


def score(case, env: TabletopEnv, designated: list[int], variant: dict) -> dict:
    """One variant's prediction of the case's samples: seconds, and its ranking against the truth."""
    oracle = SimOraclePredictor(env, workers=2, timestep=variant.get("timestep"))
    try:
        for sim in oracle.sims:
            for field in ("iterations", "ls_iterations"):
                if field in variant:
                    setattr(sim.model.opt, field, variant[field])
        oracle.set_context(PlanningContext.of_pixels(oracle.camera.project(env.object_centres()[designated])))
        t0 = time.perf_counter()
        pred = oracle.predict(case["samples"], images=False)
        seconds = time.perf_counter() - t0
    finally:
        oracle.close()
    cost, truth = pred.cost(case["goals"]), np.asarray(case["oracle_cost"])
    steps_pieces = pred.points.shape[1] * pred.points.shape[2]
    return {"seconds": round(seconds, 2), "spearman": round(spearman(cost, truth), 4),
            "elites_shared": len(set(np.argsort(cost)[:ELITES]) & set(np.argsort(truth)[:ELITES])),
            "regret_px": round(float(truth[np.argmin(cost)] - truth.min()) / steps_pieces, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.set_defaults(suite="all")
    args = case_arguments(parser).parse_args()
    t0 = time.time()
    try:
        specs = {s.name: s for s in suite(args.suite)}
    except KeyError as e:
        parser.error(e.args[0])
    cases = ranking_samples(args.proposal, list(specs.values()), args.samples, args.horizon, after=args.after, seed=args.seed)
    tasks = {}
    for case in cases:
        task = specs[case["task"]].instance()
        env = replay_case(task, case)
        try:
            tasks[case["task"]] = {name: score(case, env, list(task.designated), v) for name, v in VARIANTS.items()}
        finally:
            env.close()
        print(case["task"], json.dumps({n: [r["seconds"], r["spearman"], r["elites_shared"]] for n, r in tasks[case["task"]].items()}),
              flush=True)
    exact = sum(row["exact"]["seconds"] for row in tasks.values())
    summary = {name: {"time_ratio": round(sum(row[name]["seconds"] for row in tasks.values()) / exact, 3),
                      **{k: round(float(np.mean([row[name][k] for row in tasks.values()])), 3)
                         for k in ("spearman", "elites_shared", "regret_px")},
                      "median_spearman": round(float(np.median([row[name]["spearman"] for row in tasks.values()])), 3)}
               for name in VARIANTS}
    report = {"command": shlex.join(["experiments/oracle_timestep.py", *sys.argv[1:]]), "samples": args.samples,
              "horizon": args.horizon, "after": args.after, "seed": args.seed, "elites": ELITES, "variants": VARIANTS,
              "summary": summary, "tasks": tasks, "seconds": round(time.time() - t0, 1)}
    print(json.dumps(summary, indent=1))
    if args.out:
        write_atomic(args.out, json.dumps(report, indent=1).encode())


if __name__ == "__main__":
    main()
