"""`gvf eval`: run a method on the task suite and score it with the one metric (gvf_data.tasks.evaluate).

Methods are a registry. `scripted` is the privileged demonstrator: it proves every task is solvable and
is the upper reference for the learned methods (which later issues register here).
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.tasks import TaskInstance, TaskSpec, evaluate
from pipelines.demonstrator import ScriptedDemonstrator


@dataclass(frozen=True)
class Method:
    """A registered way of acting in a task."""

    name: str
    """Registry name (the value of --method)."""
    description: str
    """One line for listings."""
    policy: Callable[[TaskInstance, TabletopEnv, np.random.Generator], object]
    """Builds the acting policy for one run (`act(obs)`; `done` ends the run early)."""


METHODS: dict[str, Method] = {
    "scripted": Method("scripted", "the privileged scripted demonstrator (upper reference)",
                       lambda task, env, rng: ScriptedDemonstrator(task, env, rng)),
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return METHODS[name]


def run_task(task: TaskInstance, method: Method, seed: int, env: TabletopEnv | None = None) -> dict:
    """One run of `method` on `task`: the final metric, steps used and whether the tool was grasped."""
    own = env is None
    env = env or TabletopEnv(EnvConfig())
    try:
        obs = env.reset(task.layout, task.allowed_region)
        policy = method.policy(task, env, np.random.default_rng([seed, 1234]))
        steps = 0
        for steps in range(1, task.steps + 1):
            obs = env.step(policy.act(obs))
            if getattr(policy, "done", False):
                break
        tool_grasped = env.ever_lifted is not None and task.layout.objects[env.ever_lifted].spec.kind == "tool"
        return {**evaluate(env.object_positions(), task), "steps": steps, "tool_grasped": bool(tool_grasped)}
    finally:
        if own:
            env.close()


def evaluate_suite(specs: list[TaskSpec], method: str, seeds: int = 1, progress: Callable[[int, int], None] | None = None,
                   overrides: Callable[[TaskInstance, TabletopEnv], TaskInstance] | None = None) -> dict:
    """Every task x seed; per task the mean distance (cm) and success rate, then overall numbers per split."""
    if seeds <= 0:
        raise ValueError(f"--seeds must be a positive number of runs per task, got {seeds}")
    m = get_method(method)
    env = TabletopEnv(EnvConfig())
    t0, rows, done = time.time(), [], 0
    try:
        for spec in specs:
            task = spec.instance()
            if overrides is not None:
                env.reset(task.layout, task.allowed_region)
                task = overrides(task, env)
            runs = [run_task(task, m, zlib.crc32(spec.name.encode()) + s, env) for s in range(seeds)]
            done += 1
            if progress:
                progress(done, len(specs))
            rows.append({"task": spec.name, "split": spec.split, "family": task.family, "tool": spec.tool,
                         "mean_distance_cm": round(float(np.mean([r["mean_distance_cm"] for r in runs])), 2),
                         "success_rate": round(float(np.mean([r["success"] for r in runs])), 3),
                         "tool_grasped": round(float(np.mean([r["tool_grasped"] for r in runs])), 3), "runs": runs})
    finally:
        env.close()
    splits = {}
    for split in sorted({r["split"] for r in rows}):
        sel = [r for r in rows if r["split"] == split]
        splits[split] = {"tasks": len(sel), "mean_distance_cm": round(float(np.mean([r["mean_distance_cm"] for r in sel])), 2),
                         "success_rate": round(float(np.mean([r["success_rate"] for r in sel])), 3)}
    return {"method": method, "seeds": seeds, "tasks": rows, "splits": splits,
            "mean_distance_cm": round(float(np.mean([r["mean_distance_cm"] for r in rows])), 2),
            "success_rate": round(float(np.mean([r["success_rate"] for r in rows])), 3), "seconds": round(time.time() - t0, 1)}
