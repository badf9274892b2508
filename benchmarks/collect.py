"""Collection throughput next to the raw simulator, measured side by side in one run.

    .venv/bin/python benchmarks/collect.py [--episodes 20] [--steps 30] [--objects tools] [--source random] [--video]
                                           [--workers 1,2] [--publish-every 50] [--out FILE.json]

1. raw: the same episodes (same settings, same policy) stepped and rendered in memory, nothing written; measured
   before and after each collection, and each collection's ratio taken against the mean of the two (this
   machine's speed drifts by 20-30 % between minutes);
2. collect with each --workers count and each --publish-every batch size (0: all at the end, as one batch):
   `Collection.run()` end to end: simulate, commit each episode to the journal, publish the batches to the
   LeRobot files (gvf's writer for images, LeRobot's for video, appending to a staging copy) and write the card.
Prints frames/s of each, their ratio to raw (per worker: the cost of crash safety, the PNG encoding, the writer
and the workers' start-up), the speed-up of N workers over 1, and the seconds spent publishing (all batches, and the
last one: what is left to wait for once the last episode is simulated). Run it on an otherwise idle machine.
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
    parser.add_argument("--publish-every", default="50", help="comma-separated batch sizes to measure (0: one batch at the end)")
    parser.add_argument("--out", type=Path, help="also write the result as JSON here")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    batches = [int(b) or args.episodes for b in args.publish_every.split(",")]
    t0 = time.perf_counter()
    import lerobot.datasets.lerobot_dataset  # noqa: F401  a fixed start-up cost, reported on its own
    startup = time.perf_counter() - t0
    rows, after = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for batch in batches:
            for n in counts:
                cfg = CollectConfig(source=args.source, episodes=args.episodes, root=Path(tmp) / f"w{n}_b{batch}", steps=args.steps,
                                    objects=args.objects, use_videos=args.video, workers=n, publish_every=batch,
                                    command="benchmarks/collect.py")
                collection = Collection(cfg)
                before = raw_fps(collection, args.episodes) if after is None else after
                publish, seconds = collection.journal.publish, []

                def timed(*a, publish=publish, seconds=seconds, journal=collection.journal):
                    t, before = time.perf_counter(), journal.published()
                    publish(*a)
                    if journal.published() > before:  # a call with nothing left to publish is not a batch
                        seconds.append(time.perf_counter() - t)

                collection.journal.publish = timed
                t0 = time.perf_counter()
                summary = collection.run()
                fps = summary.frames / (time.perf_counter() - t0)
                after = raw_fps(collection, args.episodes)  # this machine's speed drifts: raw before and after each run
                raw = (before + after) / 2
                base = next((r["fps"] for r in rows if r["workers"] == 1 and r["publish_every"] == batch), None)
                rows.append({"workers": n, "publish_every": batch, "fps": round(fps, 1), "raw_fps": round(raw, 1), "ratio_to_raw_per_worker": round(fps / raw / n, 3),
                             "speedup_over_1": round(fps / base, 3) if base else None, "publish_s": round(sum(seconds), 2),
                             "last_publish_s": round(seconds[-1], 2) if seconds else 0.0})
    result = {"source": args.source, "episodes": args.episodes, "steps": args.steps, "objects": args.objects,
              "storage": "video" if args.video else "images", "cores": os.cpu_count(), "lerobot_import_s": round(startup, 2),
              "raw_step_render_fps": round(sum(r["raw_fps"] for r in rows) / len(rows), 1), "collect": rows}
    print(f"raw step+render (one process, mean of the runs before and after each row): {result['raw_step_render_fps']:.1f} "
          f"frames/s; plus {startup:.1f} s once to import lerobot")
    for row in result["collect"]:
        speed = f", {row['speedup_over_1']:.2f}x one worker" if row["speedup_over_1"] else ""
        print(f"gvf collect --workers {row['workers']} --publish-every {row['publish_every']}: {row['fps']:.1f} frames/s "
              f"(raw {row['raw_fps']:.1f}), "
              f"{row['ratio_to_raw_per_worker']:.2f} of raw per worker{speed}; publishing {row['publish_s']:.1f} s, "
              f"the last batch {row['last_publish_s']:.1f} s")
    print(json.dumps(result))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
