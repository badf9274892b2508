"""What the first replan of a run chooses between, for diagnosis (privileged): per iteration-0 sample whether it lifts
the tool, its equation-9 cost (summed over the horizon, what the planner ranks by) and where its pieces end.

    .venv/bin/python -m gvf.experiments.first_replan --task choice_two_objects --method oracle --seeds 3 \
        --proposal runs/pixevery/task_e05_s2_avg --temperature 0.5 --proposal-share 0.5 [--out FILE.json]

The replan is the one `gvf eval --method METHOD` makes at step 0 of its run SEED (the same seed stream and settings).
Per seed: how many of the iteration-0 samples lift the tool, the best of those lifting and of the rest by the summed
cost and by the last step's cost alone (the sum over the pieces of the distance to goal, px, after H steps), and
which kind the planner's pick (the lowest summed cost of all iterations) is. Where the best lifting sample ends nearer
than the best other one but costs more summed, the time sum, not the samples, keeps the tool unused.

With --every-replan each run is played to its end (as gvf eval plays it) and every replan is reported: the pieces'
distances then, the samples that lift the tool, the best lifting and other sample by the summed cost with where each
leaves the pieces after H steps (cm, replayed in the simulator), and whether the executed plan lifts the tool.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from gvf_data.env import TabletopEnv
from gvf_data.seeds import stream
from gvf_data.tasks import evaluate, get_task
from gvf.pipelines.evaluate import EvalSetup, Models, get_method, play, run_seed
from gvf.policies.cem import CEMConfig
from gvf.policies.mpc import MPCConfig


def play_out(sim: TabletopEnv, snap, seq: np.ndarray, task=None) -> tuple[bool, list[float] | None]:
    """Whether playing `seq` from `snap` lifts the tool (object 0) at any step, and with `task` each piece's distance
    to its goal (cm) after the whole of it (without, it stops at the lift)."""
    sim.restore(snap)
    lifted = False
    for a in seq:
        sim.advance(a)
        lifted = lifted or sim.holding == 0
        if lifted and task is None:
            break
    return lifted, evaluate(sim.object_positions(), task)["distances_cm"] if task is not None else None


def lifts_tool(sim: TabletopEnv, snap, seq: np.ndarray) -> bool:
    """Whether playing `seq` from `snap` lifts the tool (object 0) at any step."""
    return play_out(sim, snap, seq)[0]


def lift_counts(lifted: np.ndarray, cem: CEMConfig) -> dict:
    """Of iteration 0's sequences, as cem.plan orders them (the proposal's share of M, the Gaussian rest of M, then the
    fixed candidates: keep still, and after step 0 the previous plan shifted), how many of each kind lift the tool."""
    n_prop = cem.proposal_samples
    return {"lift_proposal": int(lifted[:n_prop].sum()), "lift_gaussian": int(lifted[n_prop:cem.samples].sum()),
            "lift_candidates": int(lifted[cem.samples:].sum())}


def every_replan(args, s: int) -> dict:
    """Run s of `gvf eval --method METHOD` played to its end; at each of its replans: the pieces' distances then, how
    many iteration-0 samples lift the tool, the best of those lifting and of the rest by the summed cost and where
    each leaves the pieces (cm, after H steps, in the simulator), and which kind the executed plan is."""
    spec, method = get_task(args.task), get_method(args.method)
    task = spec.instance()
    setup, env, sim = setup_of(args), TabletopEnv(), TabletopEnv()
    played = play(task, method, run_seed(spec, s), env, Models(setup), record=True)
    actions = np.asarray(played.policy.actions)  # (T, A) what was executed
    sim.reset(task.layout, task.allowed_region)
    start = sim.snapshot()
    rows = []
    for step, _, result, _ in played.policy.plans:
        sim.restore(start)
        for a in actions[:step]:  # the world as this replan saw it (the simulator is deterministic)
            sim.advance(a)
        snap, now = sim.snapshot(), evaluate(sim.object_positions(), task)["distances_cm"]
        held = sim.holding == 0
        outs = [play_out(sim, snap, q, task) for q in result.samples[0]]
        lifted = np.array([o[0] for o in outs])
        ends = np.array([sum(o[1]) for o in outs])  # (N,) cm summed over the pieces, after H steps
        summed = result.costs[0]
        row = {"step": step, "distances_cm": now, "holding_tool": bool(held), **lift_counts(lifted, setup.mpc.cem),
               "pick_lifts": play_out(sim, snap, result.best, task)[0]}
        for name, mask in (("lifting", lifted), ("other", ~lifted)):
            if mask.any():
                i = np.flatnonzero(mask)[np.argmin(summed[mask])]
                row[name] = {"best_summed": round(float(summed[i]), 1), "its_end_cm": round(float(ends[i]), 2),
                             "best_end_cm": round(float(ends[mask].min()), 2)}
        rows.append(row)
    sim.close(), env.close()
    return {"seed": s, "result": {k: played.result[k] for k in ("distances_cm", "success", "tool_grasp_step", "tool_moved_cm")},
            "replans": rows}


def setup_of(args) -> EvalSetup:
    """The evaluation setup of gvf eval with these planner options."""
    return EvalSetup(proposal=args.proposal, mpc=MPCConfig(
        CEMConfig(horizon=args.horizon, action_repeat=3, proposal_share=args.proposal_share), replan_every=args.replan_every,
        temperature=args.temperature, near_grasp=args.near_grasp))


def first_replan(args, s: int) -> dict:
    spec, method = get_task(args.task), get_method(args.method)
    task = spec.instance()
    setup = setup_of(args)
    env = TabletopEnv()
    obs = env.reset(task.layout, task.allowed_region)
    policy = method.build(task, env, stream(run_seed(spec, s), "planner"), Models(setup))
    policy.frames.append(obs.image), policy.states.append(obs.state), policy.pixels.append(policy.designated_pixels())
    result = policy.replan(obs)
    seqs = result.samples[0]  # (M + candidates, H, A): iteration 0
    summed = result.costs[0]  # (N,) what the planner ranked them by
    points = policy.predictor.predict(seqs, images=False).points  # (N, H, D, 2): the rollouts again, for where they end
    last = np.linalg.norm(points[:, -1] - policy.goal_pixels[None], axis=-1).sum(-1)  # (N,) px after H steps
    sim = TabletopEnv(env.config)
    sim.reset(env.layout, env.allowed_region)
    lifted = np.array([lifts_tool(sim, policy.predictor.snap, q) for q in seqs])
    row = {"seed": s, "samples": len(seqs), "proposal_samples": setup.mpc.cem.proposal_samples,
           **lift_counts(lifted, setup.mpc.cem), "pick_lifts": lifts_tool(sim, policy.predictor.snap, result.best),
           "still_last_px": round(float(last[-1]), 1)}
    for name, mask in (("lifting", lifted), ("other", ~lifted)):
        if mask.any():
            i, j = np.flatnonzero(mask)[np.argmin(summed[mask])], np.flatnonzero(mask)[np.argmin(last[mask])]
            row[name] = {"best_summed": round(float(summed[i]), 1), "its_last_px": round(float(last[i]), 1),
                         "best_last_px": round(float(last[j]), 1), "its_summed": round(float(summed[j]), 1)}
    policy.close()
    sim.close(), env.close()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True)
    parser.add_argument("--method", default="oracle")
    parser.add_argument("--seeds", type=int, default=3, help="runs 0..N-1, as gvf eval's --seeds counts them")
    parser.add_argument("--proposal", type=Path, required=True)
    parser.add_argument("--temperature", type=float, default=1.0)
    parser.add_argument("--proposal-share", type=float, default=1.0)
    parser.add_argument("--near-grasp", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=21)
    parser.add_argument("--replan-every", type=int, default=3)
    parser.add_argument("--every-replan", action="store_true", help="play each run to its end and report every replan")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    rows = [(every_replan if args.every_replan else first_replan)(args, s) for s in range(args.seeds)]
    out = {"command": "experiments/first_replan.py " + " ".join(sys.argv[1:]), "task": args.task, "runs": rows}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
