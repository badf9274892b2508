"""The planner's ceiling per split, over seeds: mean distance with its spread, success, tool use, worse than start.

    .venv/bin/python -m gvf.experiments.ceiling_table --run oracle=DIR[,DIR...] --run oracle-vmpc=DIR [--run oracle-hand=DIR ...]
        [--out benchmarks/results/ceiling_suite/ceiling.json]

Each DIR is the --out of `gvf eval --method METHOD --seeds N` (its runs/METHOD.jsonl cache); several DIRs of one
method (e.g. the seen and the novel split evaluated apart) are read together. Per split the
mean distance is averaged over the split's tasks for each seed, and the table gives the mean and the spread
(min-max) of those per-seed means; success and tool grasped are over every run of the split; "worse" counts
runs that ended farther from the goal than the start (doing nothing).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gvf_data.dataset import write_atomic
from gvf.pipelines.evaluate import method_rows, start_distance


def split_summary(rows: list[dict]) -> dict:
    seeds = min(len(r["runs"]) for r in rows)
    per_seed = [float(np.mean([r["runs"][s]["mean_distance_cm"] for r in rows])) for s in range(seeds)]
    start = {r["task"]: start_distance(r["task"]) for r in rows}  # each task drawn once
    runs = [(run, r["task"]) for r in rows for run in r["runs"]]
    return {"tasks": len(rows), "seeds": seeds, "mean_distance_cm": round(float(np.mean(per_seed)), 2),
            "spread_cm": [round(min(per_seed), 2), round(max(per_seed), 2)],
            "start_cm": round(float(np.mean(list(start.values()))), 2),
            "success_rate": round(float(np.mean([run["success"] for run, _ in runs])), 3),
            "tool_grasped": round(float(np.mean([run["tool_grasped"] for run, _ in runs])), 3),
            "worse_than_start": sum(run["mean_distance_cm"] > start[task] + 0.05 for run, task in runs),
            "runs": len(runs),
            # the tasks' wall time over their replans (rows cached before gvf eval recorded it: none)
            "seconds_per_replan": (round(float(np.mean(timed)), 2)
                                   if (timed := [r["seconds_per_replan"] for r in rows if "seconds_per_replan" in r]) else None)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", action="append", required=True, help="METHOD=DIR (repeatable)")
    parser.add_argument("--out", type=Path, default=None, help="also write the summary here (JSON)")
    args = parser.parse_args()
    summary = {}
    for item in args.run:
        method, _, outs = item.partition("=")
        rows = [row for out in outs.split(",") for row in method_rows(Path(out), method).values()]
        summary[method] = {split: split_summary([r for r in rows if r["split"] == split])
                           for split in ("seen", "novel", "choice") if any(r["split"] == split for r in rows)}
    print("| method | split | start | mean distance (spread over seeds) | solved | tool grasped | worse than start |")
    print("|---|---|---|---|---|---|---|")
    for method, splits in summary.items():
        for split, s in splits.items():
            print(f"| {method} | {split} ({s['tasks']} tasks x {s['seeds']}) | {s['start_cm']} cm | {s['mean_distance_cm']} cm "
                  f"({s['spread_cm'][0]}-{s['spread_cm'][1]}) | {s['success_rate']:.0%} | {s['tool_grasped']:.0%} | "
                  f"{s['worse_than_start']} of {s['runs']} |")
    if args.out:
        write_atomic(args.out, json.dumps({"command": "experiments/ceiling_table.py " + " ".join(f"--run {r}" for r in args.run),
                                           "summary": summary}, indent=1).encode())


if __name__ == "__main__":
    main()
