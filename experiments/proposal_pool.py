"""Would pooling the samples of several proposal models (an ensemble of training seeds) solve more tasks?

    .venv/bin/python -m gvf.experiments.proposal_pool --model NAME=REPORT[,REPORT...] --model ... [--samples 16]
        [--out benchmarks/results/proposal_crumbs/pool.json]

Each REPORT is a `proposal_quality.py --out` file (one draw); several per model are averaged. A task's per-sample
success rate p (each sample played open loop in the simulator) gives the chance that the best of M by the oracle
solves it, 1 - (1 - p)^M, if the samples are independent; pooling n_i samples of each model i gives
1 - prod_i (1 - p_i)^n_i. The expected number of tasks solved is the sum of those over the suite's tasks. This
estimates an ensemble from runs already made, without drawing a sample; beside each model's estimate the table
prints what its best of M actually solved, which says how far the estimate is to be trusted.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

from gvf_data.dataset import write_atomic


def per_task(reports: list[Path]) -> tuple[list[str], np.ndarray, float, float]:
    """Tasks, the per-sample success rate per task averaged over draws, the measured best-of-M and grasp rates."""
    rows = [json.loads(p.read_text()) for p in reports]
    tasks = [t["task"] for t in rows[0]["tasks"]]
    if any([t["task"] for t in r["tasks"]] != tasks for r in rows):
        raise SystemExit(f"the reports {', '.join(map(str, reports))} are not of the same tasks")
    rate = np.array([[t["sample_success"] for t in r["tasks"]] for r in rows]).mean(axis=0)  # (tasks,)
    solved = float(np.mean([sum(t["best_success"] for t in r["tasks"]) for r in rows]))
    return tasks, rate, solved, float(np.mean([r["grasp_rate"] for r in rows]))


def expected_solved(rates: list[np.ndarray], counts: list[int]) -> float:
    """Expected tasks solved by the best of sum(counts) samples, counts[i] of them drawn from the model of rates[i]."""
    unsolved = np.prod([(1 - r) ** n for r, n in zip(rates, counts)], axis=0)  # (tasks,)
    return float((1 - unsolved).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", required=True, help="NAME=REPORT[,REPORT...] (repeatable)")
    parser.add_argument("--samples", type=int, default=16, help="M, the samples the oracle ranks")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.samples < 1:
        raise SystemExit(f"--samples must be a positive number of samples, got {args.samples}")
    models = {}
    for spec in args.model:
        name, sep, paths = spec.partition("=")
        if not sep or not paths:
            raise SystemExit(f"--model takes NAME=REPORT[,REPORT...], got {spec!r}")
        models[name] = per_task([Path(p) for p in paths.split(",")])
    tasks = next(iter(models.values()))[0]
    if any(m[0] != tasks for m in models.values()):
        raise SystemExit("the models' reports are not of the same tasks")
    report = {"command": "experiments/proposal_pool.py " + " ".join(f"--model {m}" for m in args.model)
              + f" --samples {args.samples}", "samples": args.samples, "tasks": tasks, "models": {}, "pools": {}}
    for name, (_, rate, solved, grasp) in models.items():
        report["models"][name] = {"sample_success": [round(float(p), 3) for p in rate], "grasp_rate": round(grasp, 3),
                                  "solved_measured": round(solved, 2),
                                  "solved_expected": round(expected_solved([rate], [args.samples]), 2)}
    for k in range(2, len(models) + 1):
        for names in itertools.combinations(models, k):
            counts = [len(c) for c in np.array_split(np.arange(args.samples), k)]  # as proposal_quality --pool splits M
            report["pools"]["+".join(names)] = {"counts": counts, "solved_expected": round(
                expected_solved([models[n][1] for n in names], counts), 2)}
    never = [t for i, t in enumerate(tasks) if all(m[1][i] == 0 for m in models.values())]
    report["no_sample_of_any_model_solves"] = never
    print(f"| model or pool | samples | expected solved (best of {args.samples}) | measured |")
    print("|---|---|---|---|")
    for name, row in report["models"].items():
        print(f"| {name} | {args.samples} | {row['solved_expected']} | {row['solved_measured']} |")
    for name, row in report["pools"].items():
        print(f"| {name} | {' + '.join(map(str, row['counts']))} | {row['solved_expected']} | |")
    print(f"no sample of any model solves: {', '.join(never) or 'none'}")
    if args.out:
        write_atomic(args.out, json.dumps(report, indent=1).encode())


if __name__ == "__main__":
    main()
