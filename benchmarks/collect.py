"""Collection throughput next to the raw simulator, measured side by side in one run.

    .venv/bin/python benchmarks/collect.py [--episodes 20] [--steps 30] [--objects tools] [--source random] [--video]
                                           [--workers 1,2] [--out FILE.json]

1. raw: the same episodes (same settings, same policy) stepped and rendered in memory, nothing written;
2. collect with each --workers count: `Collection.run()` end to end: simulate, commit each episode to the
   journal, then write the LeRobot dataset (add_frame / save_episode / finalize) and the card.
Prints frames/s of each, their ratio to raw (per worker: the cost of crash safety, LeRobot's writer and the
workers' start-up) and the speed-up of N workers over 1. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from gvf_data.env import TabletopEnv
from gvf_data.layouts import episode_rng
from gvf.pipelines.collect import Collection, CollectConfig


def raw_fps(collection: Collection, episodes: int) -> float:
    """Frames/s of the same episodes simulated and rendered in memory, nothing written."""
    env = TabletopEnv(collection.env_config)
    t0 = time.perf_counter()
    frames = sum(len(collection.play(env, episode_rng(collection.cfg.seed, i)).action) for i in range(episodes))
    env.close()
    return frames / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--objects", default="tools")
    parser.add_argument("--source", default="random")
    parser.add_argument("--video", action="store_true")
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts to measure")
    parser.add_argument("--out", type=Path, help="also write the result as JSON here")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    t0 = time.perf_counter()
    import lerobot.datasets.lerobot_dataset  # noqa: F401  a fixed start-up cost, reported on its own
    startup = time.perf_counter() - t0
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in counts:
            cfg = CollectConfig(source=args.source, episodes=args.episodes, root=Path(tmp) / f"w{n}", steps=args.steps,
                                objects=args.objects, use_videos=args.video, workers=n, command="benchmarks/collect.py")
            collection = Collection(cfg)
            if not runs:
                raw = raw_fps(collection, args.episodes)
            t0 = time.perf_counter()
            summary = collection.run()
            runs[n] = summary.frames / (time.perf_counter() - t0)
    result = {"source": args.source, "episodes": args.episodes, "steps": args.steps, "objects": args.objects,
              "storage": "video" if args.video else "images", "cores": os.cpu_count(), "lerobot_import_s": round(startup, 2),
              "raw_step_render_fps": round(raw, 1),
              "collect": [{"workers": n, "fps": round(fps, 1), "ratio_to_raw_per_worker": round(fps / raw / n, 3),
                           "speedup_over_1": round(fps / runs[counts[0]], 3) if counts[0] == 1 else None} for n, fps in runs.items()]}
    print(f"raw step+render (one process): {raw:.1f} frames/s; plus {startup:.1f} s once to import lerobot")
    for row in result["collect"]:
        speed = f", {row['speedup_over_1']:.2f}x one worker" if row["speedup_over_1"] else ""
        print(f"gvf collect --workers {row['workers']} (journal + LeRobot write): {row['fps']:.1f} frames/s, "
              f"{row['ratio_to_raw_per_worker']:.2f} of raw per worker{speed}")
    print(json.dumps(result))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
