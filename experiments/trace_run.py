"""One evaluation run traced step by step, for diagnosis (privileged): where each designated piece is, how fast it
moves, what touches it, and what the hand holds.

    .venv/bin/python -m gvf.experiments.trace_run --task seen_hook_l_hook --method oracle --seed 0 \
        --proposal runs/new/models/proposal_w24 --temperature 0.5 --replan-every 6

The run is the one `gvf eval --method METHOD --seeds N` plays as its run SEED (the same seed stream), so a
row of an evaluation that ended worse than it started can be watched again here.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from gvf_data.env import TabletopEnv
from gvf_data.seeds import stream
from gvf_data.tasks import get_task, goal_distances, without_tools
from gvf.pipelines.evaluate import EvalSetup, Models, get_method, run_seed
from gvf.policies.cem import CEMConfig
from gvf.policies.mpc import MPCConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True)
    parser.add_argument("--method", required=True)
    parser.add_argument("--seed", type=int, default=0, help="the run index, as gvf eval's --seeds counts them")
    parser.add_argument("--proposal", type=Path, default=None)
    parser.add_argument("--predictor", type=Path, default=None, help="the learned methods' predictor (gvf train predictor --out)")
    parser.add_argument("--temperature", type=float, default=1.0)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--replan-every", type=int, default=3)
    args = parser.parse_args()
    spec, method = get_task(args.task), get_method(args.method)
    task = spec.instance()
    task = without_tools(task) if method.hand_only else task
    setup = EvalSetup(proposal=args.proposal, predictor=args.predictor,
                      mpc=MPCConfig(CEMConfig(action_repeat=3, iterations=args.iterations), replan_every=args.replan_every,
                                                             temperature=args.temperature))
    env = TabletopEnv()
    obs = env.reset(task.layout, task.allowed_region)
    policy = method.build(task, env, stream(run_seed(spec, args.seed), "planner"), Models(setup))
    bodies = [env.object_body(i) for i in task.designated]
    print("step | distance to goal per piece (cm) | speed per piece (cm/s) | touching each piece | holding | hand x, y, z (cm), opening")
    for t in range(task.steps):
        obs = env.step(policy.act(obs))
        touching = [sorted(env.touching(b)) for b in bodies]
        speed = [100 * float(np.linalg.norm(env.data.cvel[b][3:5])) for b in bodies]
        print(t + 1, np.round(goal_distances(env.object_positions(), task), 2).tolist(), np.round(speed, 1).tolist(),
              touching, env.holding, np.round(100 * obs.state[[0, 1, 2, 4]], 1).tolist(), sep=" | ")
    if hasattr(policy, "close"):  # a planner releases its simulators
        policy.close()
    env.close()


if __name__ == "__main__":
    main()
