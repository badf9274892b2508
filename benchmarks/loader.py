"""Predictor training batches: LeRobot's delta_timestamps reader next to gvf's in-memory loader, in one run.

    .venv/bin/python benchmarks/loader.py --root DIR [--batches 8] [--preset lean]

Both produce the same thing: batches of 16 sequences of `sequence_length` frames spaced `action_repeat`
steps apart, with the actions in between. (1) LeRobotDataset(delta_timestamps=...) read item by item (as a
DataLoader worker would, without workers: these machines have 2 cores); (2) pipelines.train_predictor:
every episode decoded once (the decode time is reported and amortised over a run), then numpy slicing.
Writes benchmarks/results/loader.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.dataset import open_dataset
from gvf.pipelines.predictor_data import sample_sequences, span
from gvf.pipelines.training import load_episodes
from gvf.policies.predictor import PredictorConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--preset", default="lean")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/loader.json"))
    args = parser.parse_args()
    cfg = PredictorConfig.preset(args.preset)
    plain = open_dataset(args.root)
    fps = plain.fps
    delta = {IMAGE_KEY: [i / fps for i in cfg.observation_delta_indices],
             STATE_KEY: [i / fps for i in cfg.observation_delta_indices],
             ACTION_KEY: [i / fps for i in cfg.action_delta_indices]}
    ds = open_dataset(args.root, delta_timestamps=delta)
    rng = np.random.default_rng(0)
    starts, ends = np.asarray(ds.meta.episodes["dataset_from_index"]), np.asarray(ds.meta.episodes["dataset_to_index"])
    ok = np.flatnonzero(ends - starts >= span(cfg))
    t0 = time.perf_counter()
    for _ in range(args.batches):
        e = rng.choice(ok, 16)
        for s, n in zip(starts[e], ends[e] - starts[e] - span(cfg) + 1):
            item = ds[int(s + rng.integers(n))]
            assert item[IMAGE_KEY].shape[0] == cfg.sequence_length
    lerobot = (time.perf_counter() - t0) / args.batches
    t0 = time.perf_counter()
    ep = load_episodes((args.root,), span(cfg))
    decode = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.batches * 10):
        sample_sequences(ep, rng, 16, cfg, "cpu")
    ours = (time.perf_counter() - t0) / (args.batches * 10)
    result = {"root": str(args.root), "frames": len(plain), "preset": args.preset, "batch": 16,
              "lerobot_delta_timestamps_s_per_batch": round(lerobot, 4), "in_memory_s_per_batch": round(ours, 5),
              "speedup": round(lerobot / ours, 1), "one_time_decode_s": round(decode, 2)}
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
