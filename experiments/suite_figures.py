"""Per-task figures of the suite, written to gvf_data/suite_figures.json for `gvf tasks` and docs/experiments/tasks.md.

    .venv/bin/python -m gvf.experiments.suite_figures --scripted DIR --hand DIR

DIR is the --out of `gvf eval` (its runs/<method>.jsonl cache; --hand may be repeated): the scripted demonstrator's and the hand-only
oracle's (`gvf eval --method oracle-hand`: Gaussian CEM with perfect predictions and the tools taken out).
Each task records the hash of the scene it was measured on; `gvf tasks` shows only figures whose scene is
still the one the suite draws, and a test fails when the suite changes under them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gvf_data.dataset import write_atomic
from gvf_data.tasks import FIGURES_FILE, SUITE
from gvf.pipelines.evaluate import method_rows, start_distance


def figure(row: dict) -> dict:
    return {"success_rate": row["success_rate"], "mean_distance_cm": row["mean_distance_cm"], "seeds": row["seeds"],
            "tool_grasped": row["tool_grasped"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scripted", type=Path, required=True, help="gvf eval --method scripted --out DIR")
    parser.add_argument("--hand", type=Path, required=True, action="append",
                        help="gvf eval --method oracle-hand --out DIR (repeatable: a later DIR's rows win, e.g. more seeds)")
    parser.add_argument("--command", default="", help="the commands that made DIRs, recorded in the file")
    args = parser.parse_args()
    scripted, hand = method_rows(args.scripted, "scripted"), {}
    for out in args.hand:
        hand.update(method_rows(out, "oracle-hand"))
    tasks = {}
    for name in SUITE:
        s, h = scripted.get(name), hand.get(name)
        if s is None or h is None or s.get("scene") != h.get("scene"):
            print(f"skipping {name}: not measured by both, or on different scenes")
            continue
        tasks[name] = {"scene": s["scene"], "scripted": figure(s), "hand_only": figure(h),
                       "hand_only_settings": h.get("settings", "M=100, 3 iterations, H=21, replan every 3 (gvf eval defaults)")}
    write_atomic(FIGURES_FILE, (json.dumps({"made_by": args.command, "tasks": tasks}, indent=1) + "\n").encode())
    print(f"wrote {FIGURES_FILE}: {len(tasks)} tasks\n")
    print(markdown(tasks))


def markdown(tasks: dict[str, dict]) -> str:
    """The per-task table docs/experiments/tasks.md quotes."""
    lines = ["| task | tool | start (cm) | scripted: solved, final cm | hand alone: solved, final cm |", "|---|---|---|---|---|"]
    for name, f in tasks.items():
        spec, s, h = SUITE[name], f["scripted"], f["hand_only"]
        start = start_distance(name)
        lines.append(f"| {name} | {spec.tool} | {start:.1f} | {s['success_rate']:.0%} of {s['seeds']}, {s['mean_distance_cm']:.1f} | "
                     f"{h['success_rate']:.0%} of {h['seeds']}, {h['mean_distance_cm']:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
