"""Where an oracle replan's time goes: the physics of one control step in the air against one in a pile, on the
scripted demonstrator's runs of the suite's tool tasks (for diagnosis), and what other solver settings would buy.

    .venv/bin/python benchmarks/physics_cost.py [--task NAME ...] [--out benchmarks/results/physics_cost.json]

Per task the demonstrator plays its run once, keeping each control step's snapshot; each step is then replayed from
its snapshot `--repeats` times (the fastest kept) with `TabletopEnv.advance`, the oracle's own step. Per step: the wall
time of its `substeps` physics steps, the contacts after it, and the constraint solver's share of MuJoCo's step timer.
Steps are grouped by contacts: `air` (none), `few` (1-15: the fingers, a held tool, resting pieces) and `pile` (16 or
more: a tool pressing pieces, each cube's corners on the table). An oracle replan runs M x iterations x H control
steps (6300 at the paper's settings) over `workers` threads, so its floor here is 6300 x the step cost / threads.

The last part times the same pile steps with three other solver settings (sparse Jacobian, pyramidal friction cones,
the CG solver), as ratios to the scene's settings in the same run. Each changes the simulation (the trajectories,
so every dataset and result here), and gvf_data/scene.py says why the cones are elliptic: it is the measure of what a
cheaper world would buy, not an option.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from gvf_data.dataset import write_atomic
from gvf_data.env import TabletopEnv
from gvf_data.tasks import get_task, suite
from gvf.policies.cem import CEMConfig

GROUPS = {"air": (0, 0), "few": (1, 15), "pile": (16, 10**6)}
VARIANTS = {"sparse Jacobian": ("jacobian", mujoco.mjtJacobian.mjJAC_SPARSE),
            "pyramidal cones": ("cone", mujoco.mjtCone.mjCONE_PYRAMIDAL),
            "CG solver": ("solver", mujoco.mjtSolver.mjSOL_CG)}


def demo_run(task, env: TabletopEnv) -> tuple[list, np.ndarray]:
    """The demonstrator's run: the snapshot before each control step, and the (T, 4) actions."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    obs = env.reset(task.layout, task.allowed_region)
    demo, snaps, actions = ScriptedDemonstrator(task, env, np.random.default_rng(0)), [], []
    for _ in range(task.steps):
        actions.append(demo.act(obs))
        snaps.append(env.snapshot())
        obs = env.step(actions[-1])
    return snaps, np.array(actions)


def time_step(env: TabletopEnv, snap, action, repeats: int) -> tuple[float, int, float]:
    """The fastest of `repeats` replays of one control step: (ms, contacts after it, the solver's share of the step)."""
    best = np.inf
    for _ in range(repeats):
        env.restore(snap)
        for k in range(mujoco.mjtTimer.mjNTIMER):
            env.data.timer[k].duration = 0.0
        t0 = time.perf_counter()
        env.advance(action)
        seconds = time.perf_counter() - t0
        if seconds < best:
            best = seconds
            timer = env.data.timer
            share = timer[mujoco.mjtTimer.mjTIMER_CONSTRAINT].duration / max(timer[mujoco.mjtTimer.mjTIMER_STEP].duration, 1e-12)
    return best * 1e3, int(env.data.ncon), float(share)


def group_of(contacts: int) -> str:
    return next(g for g, (lo, hi) in GROUPS.items() if lo <= contacts <= hi)


def summary(steps: list[dict], substeps: int, threads: int, replan_steps: int) -> dict:
    out = {}
    for g in GROUPS:
        group = [s for s in steps if s["group"] == g]
        if group:
            ms = float(np.median([s["ms"] for s in group]))
            out[g] = {"steps": len(group), "ms_per_step": round(ms, 2), "us_per_physics_step": round(ms * 1e3 / substeps, 1),
                      "solver_share": round(float(np.median([s["solver_share"] for s in group])), 2),
                      "replan_floor_s": round(replan_steps * ms / 1e3 / threads, 1)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", action="append", default=[], help="Tasks (default: every tool task of the seen and novel splits).")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="The oracle's worker threads the floor divides by (this machine's cores).")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.repeats < 1 or args.threads < 1:
        parser.error(f"--repeats and --threads must be at least 1, got {args.repeats} and {args.threads}")
    try:
        specs = [get_task(t) for t in args.task] if args.task else suite("seen") + suite("novel")
    except KeyError as e:
        parser.error(e.args[0])
    env = TabletopEnv()
    cem = CEMConfig()  # the paper's M = 100, 3 iterations, H = 21
    replan_steps = cem.samples * cem.iterations * cem.horizon
    steps, variant_ms, per_task = [], {name: [] for name in VARIANTS}, {}
    for spec in specs:
        task = spec.instance()
        snaps, actions = demo_run(task, env)
        for t, (snap, action) in enumerate(zip(snaps, actions)):
            ms, contacts, share = time_step(env, snap, action, args.repeats)
            steps.append({"task": spec.name, "step": t, "ms": ms, "contacts": contacts, "group": group_of(contacts),
                          "solver_share": share})
            if steps[-1]["group"] == "pile":  # the other settings on the same step, side by side
                for name, (field, value) in VARIANTS.items():
                    before = getattr(env.model.opt, field)
                    setattr(env.model.opt, field, value)
                    variant_ms[name].append(time_step(env, snap, action, args.repeats)[0] / ms)
                    setattr(env.model.opt, field, before)
        per_task[spec.name] = summary([s for s in steps if s["task"] == spec.name], env.config.substeps, args.threads,
                                      replan_steps)
        print(spec.name, json.dumps(per_task[spec.name]), flush=True)
    report = {"command": shlex.join(["benchmarks/physics_cost.py", *sys.argv[1:]]),
              "mujoco": mujoco.__version__, "substeps": env.config.substeps, "replan_control_steps": replan_steps,
              "threads": args.threads, "all": summary(steps, env.config.substeps, args.threads, replan_steps),
              "per_task": per_task,
              "pile_step_time_ratio_to_the_scene's_settings": {name: round(float(np.median(r)), 2) for name, r in variant_ms.items() if r}}
    env.close()
    print(json.dumps({k: report[k] for k in ("all", "pile_step_time_ratio_to_the_scene's_settings")}, indent=1))
    if args.out:
        write_atomic(args.out, json.dumps(report, indent=1).encode())


if __name__ == "__main__":
    main()
