"""`gvf eval --workers N` on an oracle split against one process, measured side by side in one run.

    .venv/bin/python benchmarks/eval_workers.py [--suite seen] [--seeds 2] [--workers 1,2] [--backend local]
        [--method oracle-vmpc | --method vmpc --predictor MODEL] [--out benchmarks/results/eval_workers.json]

Each setting runs the same `gvf eval` in a fresh process, one after the other; the speed-up is the one-process wall
time over each setting's, and the rows' results must be the same (a run depends only on its task and seed). The
default, `oracle-vmpc` (the sim oracle; its rollouts already spread over the cores in threads, which the workers then
share), needs no trained model; a learned predictor runs on one torch thread per process.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GVF = str(Path(sys.executable).parent / "gvf")


def evaluate(workers: int, backend: str, suite: str, seeds: int, samples: int, method: str, predictor: Path | None) -> tuple[float, list]:
    """Wall time (s) of one `gvf eval` and its rows' results (without their timings)."""
    with tempfile.TemporaryDirectory() as out:
        model = ["--predictor", str(Path(predictor).resolve())] if predictor else []
        args = [GVF, "eval", "--method", method, *model, "--suite", suite, "--seeds", str(seeds), "--oracle-samples",
                str(samples), "--oracle-iterations", "1", "--workers", str(workers), "--backend", backend, "--json"]
        t0 = time.perf_counter()
        proc = subprocess.run(args, capture_output=True, text=True, cwd=out,
                              env={**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}, check=True)
        seconds = time.perf_counter() - t0
    report = json.loads(proc.stdout)
    return seconds, [r["runs"] for r in report["tasks"]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="seen")
    parser.add_argument("--method", default="oracle-vmpc")
    parser.add_argument("--predictor", type=Path, help="the trained predictor of a learned method (vmpc)")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--samples", type=int, default=40, help="the oracle's CEM samples (each costs physics)")
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts; the first is the baseline")
    parser.add_argument("--backend", default="local", choices=("local", "ray"))
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    rows, base, base_runs = [], None, None
    for n in counts:
        seconds, runs = evaluate(n, args.backend if n > 1 else "local", args.suite, args.seeds, args.samples, args.method,
                                 args.predictor)
        base, base_runs = (seconds, runs) if base is None else (base, base_runs)
        rows.append({"workers": n, "backend": args.backend if n > 1 else "local", "seconds": round(seconds, 1),
                     "speedup": round(base / seconds, 2), "same_results": runs == base_runs})
        print(json.dumps(rows[-1]), flush=True)
    record = {"command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]), "cores": os.cpu_count(),
              "method": args.method, "suite": args.suite, "seeds": args.seeds, "oracle_samples": args.samples, "rows": rows}
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
