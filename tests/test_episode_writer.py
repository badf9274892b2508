"""gvf's LeRobot file writer against LeRobot's own: the same episodes read back the same, the same stats, bit for bit."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot.datasets.compute_stats import get_feature_stats

from gvf_data.dataset import open_dataset, write_lerobot
from gvf_data.env import TabletopEnv
from gvf_data.episode_writer import feature_stats
from gvf.pipelines.collect import Collection, CollectConfig


def episodes(tmp_path, source: str, n: int, steps: int = 10):
    """n real episodes of `source` (simulated in memory) and the Collection that made them."""
    maker = Collection(CollectConfig(source=source, episodes=n, root=tmp_path / "unused", steps=steps, seed=3,
                                     command="pytest"), journal=False)
    env = TabletopEnv(maker.env_config)
    try:
        return maker, [maker.episode(env, i) for i in range(n)]
    finally:
        env.close()


def write_both(tmp_path, maker, records, split: int, file_mb=None):
    """The records written by both writers, in two publications (the second resumes the dataset)."""
    roots = {}
    for name, frame_by_frame in (("gvf", False), ("lerobot", True)):
        root = roots[name] = tmp_path / name
        write_lerobot(root, enumerate(records[:split]), "local/x", maker.fps, maker.features, False, file_mb=file_mb,
                      frame_by_frame=frame_by_frame)
        write_lerobot(root, ((split + i, r) for i, r in enumerate(records[split:])), "local/x", maker.fps,
                      maker.features, False, resume=True, frame_by_frame=frame_by_frame)
    return roots["gvf"], roots["lerobot"]


def same_frames(a, b) -> None:
    assert len(a) == len(b) > 0 and a.num_episodes == b.num_episodes
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for key in x:
            assert (x[key] == y[key]).all() if hasattr(x[key], "shape") else x[key] == y[key], (i, key)


# demo: a task source, with the goal as a second camera; demo_dart: with the intended actions beside the executed ones
@pytest.mark.parametrize("source", ["random", "demo", "demo_dart"])
def test_the_same_episodes_read_back_as_from_lerobots_writer(tmp_path, source):
    maker, records = episodes(tmp_path, source, 4)
    ours, theirs = write_both(tmp_path, maker, records, split=2)
    a, b = open_dataset(ours), open_dataset(theirs)
    same_frames(a, b)
    frames = [(a[i]["observation.images.front"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in range(len(a))]
    assert np.array_equal(np.stack(frames), np.concatenate([r.images for r in records])), "PNG is lossless"
    # LeRobot's own metadata: the episodes table (the per-episode stats included) is equal column by column ...
    table = lambda root: pq.read_table(root / "meta/episodes").to_pydict()
    episodes_a, episodes_b = table(ours), table(theirs)
    assert list(episodes_a) == list(episodes_b) and any(c.startswith("stats/") for c in episodes_b)
    for column in episodes_b:
        assert episodes_a[column] == episodes_b[column], column
    # ... and so are info, tasks and the file layout (a resumed dataset starts new files), and the schema
    assert json.loads((ours / "meta/info.json").read_text()) == json.loads((theirs / "meta/info.json").read_text())
    assert a.meta.tasks.equals(b.meta.tasks)
    files = lambda root: sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files(ours) == files(theirs) and "data/chunk-000/file-001.parquet" in files(ours)
    assert pq.read_schema(ours / "data/chunk-000/file-000.parquet") == pq.read_schema(theirs / "data/chunk-000/file-000.parquet")
    stats_a, stats_b = (json.loads((r / "meta/stats.json").read_text()) for r in (ours, theirs))
    assert stats_a == stats_b, "the dataset's stats, aggregated episode by episode alike"
    if source == "demo_dart":  # the demonstrator's choices, read back beside what it executed
        column = lambda key: np.stack([a[i][key].numpy() for i in range(len(a))])
        intended, executed = column("intended_action"), column("action")
        assert np.array_equal(intended, np.concatenate([r.intended for r in records]))
        assert np.array_equal(executed, np.concatenate([r.action for r in records]))
        assert 0.2 < (intended != executed).any(axis=1).mean() < 1.0, "perturbed on the travel steps only"
        assert a.meta.features["intended_action"]["names"] == ["dx", "dy", "dz", "dyaw"]
    if source != "random":  # every frame of an episode shows its own goal
        last = int(a.meta.episodes["dataset_to_index"][-1]) - 1
        for i, record in ((0, records[0]), (last, records[-1])):
            goal = (a[i]["observation.images.goal"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            assert np.array_equal(goal, record.goal)


def test_a_full_data_file_continues_in_the_next(tmp_path):
    maker, records = episodes(tmp_path, "random", 12, steps=30)
    ours, theirs = write_both(tmp_path, maker, records, split=12, file_mb=0.3)
    a, b = open_dataset(ours), open_dataset(theirs)
    same_frames(a, b)
    files = a.meta.episodes["data/file_index"]
    assert files == sorted(files) and files[-1] >= 2, "about 70 kB an episode: a new file every few episodes"
    assert len(list((ours / "data/chunk-000").glob("*.parquet"))) == files[-1] + 1


def lerobot_cases():
    rng = np.random.default_rng(0)
    state = rng.normal(size=(30, 82)).astype(np.float32)
    state[:, 3] = 0.7  # a constant dimension (absent objects)
    state[:, 5] = np.round(state[:, 5])  # ties
    state[:, 7] = 1 + rng.normal(size=30).astype(np.float32) * 1e-6  # a range far below the values' float32 spacing
    pixels = (rng.random((30, 3, 48, 64)) * 255).astype(np.uint8)
    pixels[:, 0] = 7  # a constant channel
    scene = np.zeros((27, 3, 48, 64), np.uint8)
    scene[:, :, 10:20] = 200
    bright = (245 + rng.random((30, 3, 48, 64)) * 10).astype(np.uint8)  # float32 sums past 2^24: rounded as LeRobot's
    big = state[:, :3].copy()
    big[:, 1] = 3e7  # a constant beyond float32's unit spacing next to varying dimensions
    odd = state[:, :2].copy()
    odd[4, 0], odd[7, 1] = np.nan, np.inf  # LeRobot's own function answers for these
    return [(bright, (0, 2, 3), True), (pixels[:, :1], (0, 2, 3), True), (big, 0, False), (odd, 0, False), (state, 0, False), (np.arange(100, 127), 0, True), ((np.arange(27) / 5).astype(np.float32), 0, True),
            (np.full(27, 3), 0, True), (np.array([1.0, 2.0], np.float32), 0, True), (state[:1], 0, False),
            (pixels, (0, 2, 3), True), (scene, (0, 2, 3), True)]


@pytest.mark.parametrize("case", range(len(lerobot_cases())))
def test_stats_equal_lerobots_bit_for_bit(case):
    array, axis, keepdims = lerobot_cases()[case]
    theirs, ours = get_feature_stats(array, axis=axis, keepdims=keepdims), feature_stats(array, axis, keepdims)
    assert ours.keys() == theirs.keys()
    for key in theirs:
        assert ours[key].dtype == theirs[key].dtype and ours[key].shape == theirs[key].shape, key
        assert np.array_equal(ours[key], theirs[key], equal_nan=True), key


def test_stats_equal_lerobots_on_random_columns():
    rng = np.random.default_rng(1)
    for trial in range(100):
        n = int(rng.integers(2, 60))
        array = (rng.normal(size=(n, 4)) * rng.choice([1e-6, 1, 100]) + rng.choice([0, 5])).astype(np.float32)
        if trial % 3 == 0:
            array = np.round(array)  # ties
        theirs, ours = get_feature_stats(array, axis=0, keepdims=False), feature_stats(array, 0, False)
        assert all(np.array_equal(ours[k], theirs[k]) for k in theirs), trial
