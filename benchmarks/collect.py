"""Collection throughput next to the raw simulator, measured side by side in one run.

    .venv/bin/python benchmarks/collect.py [--episodes 20] [--steps 30] [--objects tools] [--source random] [--video]

1. raw: the same episodes (same settings, same policy) stepped and rendered in memory, nothing written;
2. collect: `Collection.run()` end to end: simulate, commit each episode to the journal, then write the
   LeRobot dataset (add_frame / save_episode / finalize) and the card.
Prints frames/s of both and their ratio (the cost of crash safety and LeRobot's writer).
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
from pipelines.collect import Collection, CollectConfig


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
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = CollectConfig(source=args.source, episodes=args.episodes, root=Path(tmp) / "bench", steps=args.steps,
                            objects=args.objects, use_videos=args.video, command="benchmarks/collect.py")
        collection = Collection(cfg)
        t0 = time.perf_counter()
        import lerobot.datasets.lerobot_dataset  # noqa: F401  a fixed start-up cost, reported on its own
        startup = time.perf_counter() - t0
        raw = raw_fps(collection, args.episodes)
        t0 = time.perf_counter()
        summary = collection.run()
        collect = summary.frames / (time.perf_counter() - t0)
    result = {"source": args.source, "episodes": args.episodes, "steps": args.steps, "objects": args.objects, "storage": "video" if args.video else "images",
              "lerobot_import_s": round(startup, 2), "raw_step_render_fps": round(raw, 1), "collect_fps": round(collect, 1), "ratio": round(collect / raw, 3)}
    print(f"raw step+render: {raw:.1f} frames/s | gvf collect (journal + LeRobot write): {collect:.1f} frames/s | "
          f"ratio {collect / raw:.2f} | plus {startup:.1f} s once to import lerobot")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
