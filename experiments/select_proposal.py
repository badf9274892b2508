"""Picking a proposal checkpoint by rollouts on held-out scenes, and whether that pick holds on the suite.

    .venv/bin/python -m gvf.experiments.select_proposal --run runs/pixevery/task_e05_s1_avg [--run DIR2 ...]
        [--steps 4000,4500,5000,5500,6000] [--scenes 4] [--near-grasp 4] [--temperature 0.5] [--draws 3]
        --out benchmarks/results/proposal_crumbs/select_....json

Held-out NLL does not rank proposals by what the planner needs (their samples grasping the tool and moving the
pieces), and the training seed moves those as much as any lever. Robot-learning practice picks a checkpoint by
rollout success instead; here it must not be the suite's own tasks, or the pick is tuned on the test. So each
seen task's family and tool is drawn again at other scene seeds (`--scenes` per task, kept only where the scripted
demonstrator solves the scene once, as the suite's seeds were chosen), and every candidate (each run's checkpoints
at `--steps`, and the run's final model, which is the average where it trained with --average-from) is scored
there by proposal_quality's open-loop best of M: grasp rate, best of M solved, one sample's success. Then, with
`--draws` D > 0, every candidate is scored on the suite's own seen tasks as proposal_quality.py scores it (the
same streams, so the final models' rows repeat that script's reports): how well the validation pick does on the test.

The report is rewritten after each candidate, and a rerun with the same --out skips the candidates it holds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from gvf.experiments.proposal_quality import oracle_best_of_m, play  # noqa: E402

from gvf_data.dataset import write_atomic  # noqa: E402
from gvf_data.env import TabletopEnv  # noqa: E402
from gvf_data.tasks import suite  # noqa: E402
from gvf.pipelines.demonstrator import ScriptedDemonstrator  # noqa: E402
from gvf.pipelines.eval_predictor import spearman  # noqa: E402
from gvf.policies.factory import PROPOSERS, load_model  # noqa: E402

VALIDATION_SEED = 5000  # scene seeds from here on: far from the suite's (101-304); demos draw scenes from other streams


def validation_scenes(env: TabletopEnv, specs: list, per_task: int, tries: int = 40) -> list[tuple[str, int, object]]:
    """(suite task, scene seed, instance): per suite task of `specs`, the first `per_task` scene seeds from
    VALIDATION_SEED on (offset by the task's place in the list) that draw a feasible layout and whose scene the
    scripted demonstrator solves in one run."""
    scenes = []
    for k, spec in enumerate(specs):
        found = 0
        for j in range(tries):
            seed = VALIDATION_SEED + 100 * k + j
            try:
                task = replace(spec, seed=seed).instance()
            except RuntimeError:  # no feasible layout drawn from this seed (the suite's seeds were picked to have one)
                continue
            demo = ScriptedDemonstrator(task, env, np.random.default_rng(seed))
            if play(env, task, lambda obs, t: demo.act(obs))["success"]:
                scenes.append((spec.name, seed, task))
                found += 1
                if found == per_task:
                    break
        if found < per_task:
            raise RuntimeError(f"{spec.name}: only {found} of {tries} validation scenes are solved by the demonstrator")
    return scenes


def score(policy, tasks: list[tuple[str, int, object]], env: TabletopEnv, seeds: list[int], args) -> dict:
    """Open-loop best of M on each (name, seed, task), drawn from stream seeds[i]: the means, and per task."""
    rows = [{"task": name, "scene_seed": scene, **oracle_best_of_m(policy, task, args.samples, s, env, args.temperature,
                                                                  near_grasp=args.near_grasp)}
            for (name, scene, task), s in zip(tasks, seeds)]
    return {"grasp_rate": round(float(np.mean([r["grasp_rate"] for r in rows])), 3),
            "solved": round(float(np.mean([r["best_success"] for r in rows])), 3),
            "sample_success": round(float(np.mean([r["sample_success"] for r in rows])), 4),
            "per_task": [{key: r[key] for key in ("task", "scene_seed", "grasp_rate", "best_success", "sample_success")}
                         for r in rows]}


def candidates(run: Path, steps: list[int]) -> list[tuple[str, Path]]:
    """(label, model folder): the run's checkpoints at `steps`, then its final model."""
    info = json.loads((run / "train_info.json").read_text())
    final = f"average from {info['average_from']}" if info.get("average_from") else f"step {info['steps']}"
    return [(f"step {s}", run / "checkpoints" / f"{s:06d}" / "pretrained_model") for s in steps] + [(final, run / "pretrained_model")]


def suite_mean(row: dict, key: str) -> float:
    """A candidate's score on the suite, the mean over its draws."""
    return round(float(np.mean([t[key] for t in row["test"]])), 3)


def summary(rows: list[dict]) -> dict:
    """Per run: the validation pick (most validation tasks solved by the best of M, then one sample's success) and its
    test score beside the run's final model and its best candidate on the test; over all candidates: how the validation
    ranks them against the test (Spearman of the validation's solved and grasp rate with the test's means)."""
    out = {"runs": {}}
    for run in dict.fromkeys(r["run"] for r in rows):
        mine = [r for r in rows if r["run"] == run]
        pick = max(mine, key=lambda r: (r["validation"]["solved"], r["validation"]["sample_success"]))
        named = (("validation_pick", pick), ("final", mine[-1]))
        if mine[0]["test"]:
            named += (("test_best", max(mine, key=lambda r: (suite_mean(r, "solved"), suite_mean(r, "grasp_rate")))),)
        out["runs"][run] = {name: {"label": r["label"], **({"test_solved": suite_mean(r, "solved"),
                                                            "test_grasp_rate": suite_mean(r, "grasp_rate")} if r["test"] else {})}
                            for name, r in named}
    if rows and rows[0]["test"]:
        for key in ("solved", "grasp_rate"):
            out[f"spearman_{key}"] = round(spearman([r["validation"][key] for r in rows], [suite_mean(r, key) for r in rows]), 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", action="append", required=True, help="a `gvf train proposal --out` folder (repeatable)")
    parser.add_argument("--steps", default="4000,4500,5000,5500,6000", help="checkpoint steps to score, comma-separated")
    parser.add_argument("--scenes", type=int, default=4, help="validation scenes per seen task")
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--near-grasp", type=int, default=4)
    parser.add_argument("--temperature", type=float, default=0.5)
    parser.add_argument("--draws", type=int, default=3, help="draws on the suite's own seen tasks (0: validation only)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    steps = [int(s) for s in args.steps.split(",") if s]
    for flag, value, least in (("--scenes", args.scenes, 1), ("--samples", args.samples, 1),
                               ("--near-grasp", args.near_grasp, 1), ("--draws", args.draws, 0)):
        if value < least:
            parser.error(f"{flag} must be at least {least}, got {value}")
    if not args.temperature > 0:
        parser.error(f"--temperature must be positive (1 = the model itself), got {args.temperature}")
    for run in map(Path, args.run):
        missing = ["train_info.json"] * (not (run / "train_info.json").exists()) + [
            f"checkpoints/{s:06d}" for s in steps if not (run / "checkpoints" / f"{s:06d}").is_dir()]
        if missing:
            parser.error(f"--run {run}: a `gvf train proposal --out` folder with checkpoints at every --steps "
                         f"(--save-every) is needed; missing {', '.join(missing)}")
    out = Path(args.out)
    settings = {"scenes_per_task": args.scenes, "samples": args.samples, "near_grasp": args.near_grasp,
                "temperature": args.temperature, "draws": args.draws}
    report = json.loads(out.read_text()) if out.exists() else {
        "command": " ".join(["experiments/select_proposal.py", *sys.argv[1:]]), **settings, "candidates": []}
    changed = [f"{key} {report[key]} -> {value}" for key, value in settings.items() if report[key] != value]
    if changed:  # a resumed report holds one setting's scores only
        parser.error(f"--out {out} holds scores made with other settings ({', '.join(changed)}); give another --out")
    done = {(c["run"], c["label"]) for c in report["candidates"]}
    env = TabletopEnv()
    t0 = time.time()
    scenes = validation_scenes(env, suite("seen"), args.scenes)
    report["validation_scenes"] = [[name, seed] for name, seed, _ in scenes]
    test = [(spec.name, spec.seed, spec.instance()) for spec in suite("seen")]
    for run in args.run:
        for label, folder in candidates(Path(run), steps):
            if (run, label) in done:
                continue
            policy = load_model(folder, PROPOSERS)
            row = {"run": run, "label": label, "validation": score(policy, scenes, env, list(range(len(scenes))), args)}
            # proposal_quality.py --seed d draws task k from stream d + k: the same samples as its reports
            row["test"] = [score(policy, test, env, [d + k for k in range(len(test))], args) for d in range(args.draws)]
            report["candidates"].append(row)
            report["summary"] = summary(report["candidates"])
            tests = " / ".join(f"{t['grasp_rate']:.2f} {round(10 * t['solved'])}" for t in row["test"])
            print(f"{run} {label}: validation grasp {row['validation']['grasp_rate']:.3f} solved "
                  f"{row['validation']['solved']:.3f} sample {row['validation']['sample_success']:.4f}; test {tests} "
                  f"({time.time() - t0:.0f} s)", flush=True)
            write_atomic(out, json.dumps(report, indent=1).encode())
    env.close()


if __name__ == "__main__":
    main()
