"""Mesa's rasteriser threads against none, for gvf's step + render, measured side by side in one run.

    .venv/bin/python benchmarks/render_threads.py [--episodes 60] [--out benchmarks/results/render_threads.json]

Each setting runs the same random episodes (step + render, nothing written) in fresh processes: one alone, then two
side by side (as `--workers 2` runs). LP_NUM_THREADS = the core count is Mesa's own default; 0 draws in the calling
thread (gvf's default, gvf_data/__init__.py). Also checks that both settings render the same pixels.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def child(episodes: int) -> None:
    """Frames/s of `episodes` random episodes, and a hash of their frames (printed as JSON)."""
    from gvf_data.env import TabletopEnv
    from gvf_data.layouts import episode_rng
    from gvf.pipelines.collect import Collection, CollectConfig

    c = Collection(CollectConfig(source="random", episodes=episodes, root=Path("unused")), journal=False)
    env = TabletopEnv(c.env_config)
    h, frames, t0 = hashlib.sha256(), 0, time.perf_counter()
    for i in range(episodes):
        ep = c.play(env, episode_rng(0, i))
        frames += len(ep.action)
        h.update(ep.images.tobytes())
    print(json.dumps({"fps": frames / (time.perf_counter() - t0), "sha256": h.hexdigest()[:16]}))


def run(threads: int, side_by_side: int, episodes: int) -> list[dict]:
    env = {**os.environ, "LP_NUM_THREADS": str(threads), "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, __file__, "--child", str(episodes)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True) for _ in range(side_by_side)]
    return [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.child)
    cores = os.cpu_count()
    rows = []
    for threads in (cores, 0):
        for n in (1, 2):
            got = run(threads, n, args.episodes)
            rows.append({"LP_NUM_THREADS": threads, "processes": n, "fps_each": [round(g["fps"], 1) for g in got],
                         "fps_total": round(sum(g["fps"] for g in got), 1), "sha256": sorted({g["sha256"] for g in got})})
            print(rows[-1], flush=True)
    same = len({h for r in rows for h in r["sha256"]}) == 1
    alone = {r["LP_NUM_THREADS"]: r["fps_total"] for r in rows if r["processes"] == 1}
    pair = {r["LP_NUM_THREADS"]: r["fps_total"] for r in rows if r["processes"] == 2}
    report = {"episodes": args.episodes, "cores": cores, "rows": rows, "same_pixels": same,
              "speedup_alone": round(alone[0] / alone[cores], 3), "speedup_side_by_side": round(pair[0] / pair[cores], 3)}
    print(json.dumps({k: v for k, v in report.items() if k != "rows"}))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
