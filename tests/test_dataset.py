"""Datasets on disk: LeRobot round trip, reproducibility, resume/extend, refusals that write nothing."""


import json
import os
from pathlib import Path

import numpy as np
import pytest

from gvf_data.dataset import DatasetError, EpisodeJournal, EpisodeRecord, episode_infos, open_dataset
from gvf_data.env import TabletopEnv
from gvf.pipelines.collect import Collection, CollectConfig
from conftest import tree


def collect(root, episodes=3, **kw):
    cfg = CollectConfig(source="random", episodes=episodes, root=root, steps=kw.pop("steps", 8), command="pytest", **kw)
    return Collection(cfg).run()


def simulated(root, index, **kw) -> EpisodeRecord:
    """Episode `index` as `collect(root, **kw)` simulates it, made again in memory (nothing read from disk)."""
    cfg = CollectConfig(source="random", episodes=index + 1, root=root, steps=kw.pop("steps", 8), command="pytest", **kw)
    maker = Collection(cfg, journal=False)
    env = TabletopEnv(maker.env_config)
    try:
        return maker.episode(env, index)
    finally:
        env.close()


def frames(root):
    """Every frame of a dataset as read back through LeRobotDataset: (images uint8, state, action, env_state)."""
    ds = open_dataset(root)
    items = [ds[i] for i in range(len(ds))]
    img = np.stack([(it["observation.images.front"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for it in items])
    return img, *(np.stack([it[k].numpy() for it in items]) for k in ("observation.state", "action", "observation.environment_state"))


def test_lerobot_round_trip_equals_what_was_simulated(tmp_path):
    root = tmp_path / "ds"
    summary = collect(root, episodes=3, seed=4)
    assert summary.episodes == 3 and summary.frames == 24 and summary.new_episodes == 3
    ds = open_dataset(root)
    assert ds.num_episodes == 3 and len(ds) == 24 and ds.fps == 5
    assert ds.meta.info.codebase_version == "v3.0"
    assert set(ds.features) >= {"observation.images.front", "observation.state", "action", "observation.environment_state"}
    img, state, action, env_state = frames(root)
    for e in range(3):
        lo, hi = int(ds.meta.episodes["dataset_from_index"][e]), int(ds.meta.episodes["dataset_to_index"][e])
        rec = simulated(root, e, seed=4)
        assert np.array_equal(img[lo:hi], rec.images), "images are stored losslessly"
        assert np.array_equal(state[lo:hi], rec.state) and np.array_equal(action[lo:hi], rec.action)
        assert np.array_equal(env_state[lo:hi], rec.env_state)
        assert [int(ds[i]["frame_index"]) for i in range(lo, hi)] == list(range(8))
        assert ds[lo]["task"] == "random interaction with tools on the table"
    # Privileged state = the simulated object positions; the state's z is the fingertip height.
    assert np.all(env_state[:, 2] == 1.0) and np.all(state[:, 2] >= 0.0)
    infos = episode_infos(root)
    assert [i["episode_index"] for i in infos] == [0, 1, 2]
    assert all(i["seed"] == 4 and i["source"] == "random" and i["tool_splits"] == ["train"] * len(i["tools"]) for i in infos)
    card = (root / "README.md").read_text()
    assert "task_categories:\n- robotics" in card and "license: apache-2.0" in card and "LeRobot" in card
    assert "gvf collect" not in card and "pytest" in card  # the command recorded is the one given
    assert "lerobot 0.6.1" in card and "| episodes | 3 |" in card


def test_same_seed_same_bits_other_seed_other_data(tmp_path):
    collect(tmp_path / "a", seed=9)
    collect(tmp_path / "b", seed=9)
    collect(tmp_path / "c", seed=10)
    a, b, c = frames(tmp_path / "a"), frames(tmp_path / "b"), frames(tmp_path / "c")
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[2], c[2])


def test_extend_keeps_existing_episodes_and_equals_a_fresh_run(tmp_path):
    collect(tmp_path / "grow", episodes=2, seed=1)
    first = frames(tmp_path / "grow")
    summary = collect(tmp_path / "grow", episodes=4, seed=1)
    assert summary.new_episodes == 2 and summary.episodes == 4
    grown = frames(tmp_path / "grow")
    assert all(np.array_equal(x[:16], y) for x, y in zip(grown, first))
    collect(tmp_path / "fresh", episodes=4, seed=1)
    assert all(np.array_equal(x, y) for x, y in zip(grown, frames(tmp_path / "fresh")))
    again = collect(tmp_path / "grow", episodes=4, seed=1)  # nothing to do: nothing rewritten
    assert again.new_episodes == 0


@pytest.mark.parametrize("change, message", [
    ({"height": 32}, "height: existing 48 vs requested 32"),
    ({"seed": 5}, "seed"),
    ({"use_videos": True}, "use_videos"),
    ({"objects": "household"}, "objects"),
])
def test_reopening_with_other_settings_is_refused_before_writing(tmp_path, change, message):
    root = tmp_path / "ds"
    collect(root, episodes=2, seed=1)
    before = tree(root)
    with pytest.raises(DatasetError, match=message):
        Collection(CollectConfig(source="random", episodes=3, root=root, steps=8, **{"seed": 1, **change}))
    assert tree(root) == before


def test_foreign_or_shrinking_roots_are_refused(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        Collection(CollectConfig(source="random", episodes=1, root=other))
    root = tmp_path / "ds"
    collect(root, episodes=3)
    before = tree(root)
    with pytest.raises(DatasetError, match="already holds 3 episodes"):
        Collection(CollectConfig(source="random", episodes=2, root=root, steps=8))
    assert tree(root) == before


def test_video_storage_opens_with_pyav(tmp_path):
    root = tmp_path / "vid"
    collect(root, episodes=2, seed=2, use_videos=True)
    ds = open_dataset(root)
    assert ds.meta.video_keys == ["observation.images.front"]
    img, state, _, _ = frames(root)
    exact = simulated(root, 0, seed=2, use_videos=True).images
    assert img.shape == (16, 48, 64, 3)
    assert np.abs(img[:8].astype(int) - exact.astype(int)).mean() < 6, "lossy, but the same pictures"


def test_batches_are_published_as_they_complete_and_the_journal_empties(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    seen, publish = [], EpisodeJournal.publish

    def watched(self, upto, *args):
        publish(self, upto, *args)
        seen.append((upto, open_dataset(root).num_episodes, len(self.journalled())))

    monkeypatch.setattr(EpisodeJournal, "publish", watched)
    collect(root, episodes=5, seed=3, publish_every=2)
    assert seen == [(2, 2, 0), (4, 4, 0), (5, 5, 0)], "readable 2 at a time; what is published leaves the journal"
    collect(tmp_path / "whole", episodes=5, seed=3)  # one batch at the end
    assert all(np.array_equal(x, y) for x, y in zip(frames(root), frames(tmp_path / "whole")))
    assert episode_infos(root) == episode_infos(tmp_path / "whole")
    assert not list(root.rglob("*.npz")) and not (root / ".gvf" / "merge").exists()
    size = lambda d: sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
    lerobot = sum(size(root / d) for d in ("meta", "data", "images") if (root / d).exists())
    assert size(root) <= 1.05 * lerobot, "at the end the LeRobot files are (nearly) all there is (the card, the manifest)"


class Killed(BaseException):
    """Stands in for a SIGKILL at an exact line (tests/test_crash.py kills real processes)."""


def test_a_publication_killed_while_moving_its_files_in_is_finished_by_the_next_run(tmp_path, monkeypatch):
    root, replace = tmp_path / "ds", os.replace

    def dies_between_meta_and_data(src, dst):  # while the second batch (2 already published) is moved in
        if Path(src).parent.name == "merge" and Path(src).name == "data" and (root / ".gvf" / "published.json").exists():
            raise Killed
        replace(src, dst)

    monkeypatch.setattr(os, "replace", dies_between_meta_and_data)
    with pytest.raises(Killed):
        collect(root, episodes=4, seed=3, publish_every=2)
    monkeypatch.undo()
    assert json.loads((root / ".gvf" / "published.json").read_text())["episodes"] == 2  # the move had begun
    assert (root / ".gvf" / "publishing.json").exists() and (root / ".gvf" / "merge" / "data").exists()
    summary = collect(root, episodes=4, seed=3, publish_every=2)  # finishes the move, then has nothing to simulate
    assert summary.new_episodes == 0 and open_dataset(root).num_episodes == 4
    collect(tmp_path / "whole", episodes=4, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(frames(root), frames(tmp_path / "whole")))
    assert not (root / ".gvf" / "publishing.json").exists() and not list(root.rglob("*.npz"))


def test_the_journal_holds_the_frames_as_png_and_still_reads_an_older_gvfs_arrays(tmp_path):
    rec = simulated(tmp_path / "ds", 0, seed=6)
    journal = EpisodeJournal(tmp_path / "ds", {"source": "random"})
    journal.start()
    journal.commit(0, rec)
    back = journal.load(0)
    assert np.array_equal(back.images, rec.images) and len(back.png) == len(rec.images)
    assert all(p[:8] == b"\x89PNG\r\n\x1a\n" for p in back.png)
    # an episode committed by an older gvf: the frames as a compressed array, no PNG
    np.savez_compressed(journal.episodes_dir / "episode_000001.npz", images=rec.images, state=rec.state, action=rec.action,
                        env_state=rec.env_state, task=np.array(rec.task), info=np.array(json.dumps(rec.info)))
    old = journal.load(1)
    assert old.png is None and np.array_equal(old.images, rec.images) and old.info == back.info
