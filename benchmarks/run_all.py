"""`make bench`: every benchmark that needs no trained model, one after another in one run, and one report.

    .venv/bin/python benchmarks/run_all.py [--out benchmarks/results/bench] [--only collect,plan,...]

Each benchmark runs as its own script (a fresh process, as a user runs it) at a size that fits a few minutes on 2 CPU
cores, writes its JSON under OUT, and the report (OUT/report.json and OUT/report.md) gathers them with each one's
command and wall time. Every benchmark measures its own ratios side by side inside its run (a speed-up, a share of
time); the report quotes them, it does not compare across machines. The loader benchmark reads a small random
dataset collected first (into OUT/data, deleted at the end). The diagnosis scripts behind docs/experiments/ need
trained models and are not run here (gvf/experiments/).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

PY = sys.executable
HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
GVF = str(Path(sys.executable).parent / "gvf")


def shown(arg: str) -> str:
    """A command's word as the report shows it: the interpreter as `python`, paths relative to the repository."""
    if arg == PY:
        return "python"
    path = Path(arg)
    return str(path.relative_to(ROOT)) if path.is_absolute() and path.is_relative_to(ROOT) else arg


def benchmarks(out: Path) -> dict[str, list[str]]:
    """Name -> the command that runs it (its JSON written to out/NAME.json)."""
    data = out / "data" / "random"
    return {
        "collect": [PY, str(HERE / "collect.py"), "--episodes", "60", "--workers", "1,2", "--out", str(out / "collect.json")],
        "render_threads": [PY, str(HERE / "render_threads.py"), "--episodes", "60", "--out", str(out / "render_threads.json")],
        "loader": [PY, str(HERE / "loader.py"), "--root", str(data), "--batches", "4", "--out", str(out / "loader.json")],
        "plan": [PY, str(HERE / "plan.py"), "--presets", "lean,points", "--out", str(out / "plan.json")],
        "physics_cost": [PY, str(HERE / "physics_cost.py"), "--task", "seen_sweep_brush", "--repeats", "1",
                         "--out", str(out / "physics_cost.json")],
        "eval_workers": [PY, str(HERE / "eval_workers.py"), "--suite", "seen", "--seeds", "1", "--samples", "20",
                         "--workers", "1,2", "--out", str(out / "eval_workers.json")],
    }


HEADLINES = {  # name -> the figure the report quotes from its result: each a ratio measured side by side in its run
    "collect": lambda r: (f"collection at {r['collect'][0]['ratio_to_raw_per_worker']:.2f} of raw step + render; 2 workers "
                          f"{r['collect'][1]['speedup_over_1']:.2f}x one"),
    "render_threads": lambda r: f"Mesa's threads {r['speedup_alone']:.2f}x alone, {r['speedup_side_by_side']:.2f}x side by side",
    "loader": lambda r: f"in-memory batches {r['speedup']:.0f}x LeRobot's delta_timestamps reader",
    "plan": lambda r: "one replan: " + ", ".join(f"{p['preset']} {p['seconds_per_replan']} s" for p in r["presets"]),
    "physics_cost": lambda r: (f"a control step in the pile {r['all']['pile']['ms_per_step'] / r['all']['air']['ms_per_step']:.0f}x "
                               "one in the air"),
    "eval_workers": lambda r: (f"2 workers {r['rows'][1]['speedup']:.2f}x one process, the same results: "
                               f"{all(row['same_results'] for row in r['rows'])}"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/bench"))
    parser.add_argument("--only", default="", help="comma-separated names (default: all)")
    args = parser.parse_args()
    out = args.out
    table = benchmarks(out)
    names = [n for n in args.only.split(",") if n] or list(table)
    unknown = sorted(set(names) - set(table))
    if unknown:
        sys.exit(f"unknown benchmark(s) {', '.join(unknown)}; valid: {', '.join(table)}")
    out.mkdir(parents=True, exist_ok=True)
    if "loader" in names:  # its input: a small random dataset, collected once
        shutil.rmtree(out / "data", ignore_errors=True)
        subprocess.run([GVF, "collect", "--source", "random", "--episodes", "8", "--root", str(out / "data" / "random"),
                        "--seed", "0"], check=True, capture_output=True)
    report = {"command": " ".join(["python", *map(shown, sys.argv)]), "benchmarks": {}}
    for name in names:
        cmd = table[name]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        seconds = round(time.perf_counter() - start, 1)
        result_file = out / f"{name}.json"
        entry = {"command": " ".join(map(shown, cmd)), "seconds": seconds, "ok": proc.returncode == 0}
        if proc.returncode == 0 and result_file.exists():
            entry["result"] = json.loads(result_file.read_text())
            entry["headline"] = HEADLINES[name](entry["result"])
        else:
            entry["error"] = proc.stderr[-2000:]
        report["benchmarks"][name] = entry
        print(f"{name}: {'ok' if entry['ok'] else 'FAILED'} in {seconds} s", flush=True)
    shutil.rmtree(out / "data", ignore_errors=True)
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    lines = ["# Benchmarks (`make bench`)", "", f"`{report['command']}`", "", "| benchmark | measured | seconds | command |",
             "|---|---|---|---|"]
    lines += [f"| {n} | {e.get('headline', 'FAILED')} | {e['seconds']} | `{e['command']}` |" for n, e in report["benchmarks"].items()]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"-> {out / 'report.json'}, {out / 'report.md'}")
    if not all(e["ok"] for e in report["benchmarks"].values()):
        sys.exit(1)


if __name__ == "__main__":
    main()
