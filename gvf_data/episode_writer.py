"""LeRobot v3.0 image datasets written from whole episodes already in memory.

Why not `LeRobotDataset.add_frame` / `save_episode`: that writer is built for frames that arrive one at a time
from a robot. It writes each camera frame to a PNG file, then `save_episode` builds a `datasets.Dataset` of
the paths, reads the files back through `datasets.map` to embed them, and loads them once more for the stats:
7.7 ms a frame here, more than the 5.1 ms it takes to simulate and render the frame. A collection has the whole
episode in memory, so this writer makes the same files directly, at 0.5 ms a frame:
- the data parquet in LeRobot's own schema (`get_hf_features_from_features`), one row group per episode, a new
  file once `data_files_size_in_mb` is reached and a resumed dataset starting a new file, as LeRobot's writer
  does; the frames are the PNG bytes the journal holds (encoded by the worker that simulated the episode);
- the per-episode stats as LeRobot computes them, bit for bit (`feature_stats`: LeRobot's histogram quantile
  estimate read off the sorted samples instead of built bin by bin in Python);
- everything under `meta/` (tasks, the episodes table, info, the aggregated stats) by LeRobot's own
  `LeRobotDatasetMetadata`, less two of its per-batch costs (`BatchMetadata`).
tests/test_episode_writer.py writes the same episodes with both writers and checks that LeRobotDataset reads back
the same frames, episodes table, info, tasks and stats, and the stats against LeRobot's function bit for bit.

Video datasets (`--video`) still go through LeRobot's writer (gvf_data/dataset.py): encoding the MP4 is their
cost, and LeRobot's encoder and video concatenation are the ones to trust.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import (DEFAULT_QUANTILES, RunningQuantileStats, _prepare_array_for_stats,
                                            _reshape_stats_by_axis, aggregate_stats, auto_downsample_height_width,
                                            get_feature_stats, sample_indices)
from lerobot.datasets.dataset_metadata import CODEBASE_VERSION, LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.io_utils import get_file_size_in_mb, load_info, load_stats, load_tasks, write_info, write_stats
from lerobot.datasets.utils import EPISODES_DIR, check_version_compatibility, update_chunk_file_indices
from lerobot.utils.utils import flatten_dict

from gvf_data.constants import ACTION_KEY, ENV_KEY, GOAL_KEY, IMAGE_KEY, INTENDED_KEY, STATE_KEY
from gvf_data.dataset import png


# ---- LeRobot's per-episode stats, without its per-dimension loops ---------------------------------------

BINS = RunningQuantileStats()._num_quantile_bins  # LeRobot's histogram resolution for the quantiles (5000)


def feature_stats(array: np.ndarray, axis, keepdims: bool) -> dict[str, np.ndarray]:
    """LeRobot's `get_feature_stats(array, axis, keepdims)` of one episode: the same numbers, bit for bit, faster.

    LeRobot estimates each quantile from a 5000-bin histogram per dimension (edges from the min to the max), built
    with `np.histogram` and read off its cumulative sum, one dimension and one quantile at a time in Python: 24 ms
    an episode for the 82 numbers of the environment state, more than the episode took to simulate. The same
    estimate needs only the sorted samples (or, for uint8 pixels, their 256 counts): the bin a quantile falls in
    is the bin of the sample that reaches its target count, and the counts below the bin's two edges give the
    interpolation. Min, max, mean and std are computed exactly as LeRobot computes them (float32, one batch)."""
    reshaped, sample_count = _prepare_array_for_stats(array, axis)  # (N, D)
    batch = reshaped.astype(np.result_type(reshaped.dtype, np.float32), copy=False)
    floats = np.issubdtype(reshaped.dtype, np.floating)  # (integers, pixels among them, are finite and square finitely)
    # A NaN or inf squares to itself, so finite squares mean finite values whose squares do not overflow float32 either.
    if reshaped.ndim != 2 or reshaped.shape[0] < 2 or floats and not np.isfinite(batch ** 2).all():
        return get_feature_stats(array, axis, keepdims)  # LeRobot's special cases (no quantiles; NaN, inf) and shapes
    n, d = batch.shape  # gvf never has: LeRobot's own function
    pixels = reshaped.dtype == np.uint8
    if pixels:  # the 256 values and how often each occurs, per channel
        values = np.broadcast_to(np.arange(256, dtype=batch.dtype)[:, None], (256, d))
        weights = np.stack([np.bincount(reshaped[:, c], minlength=256) for c in range(d)], axis=1)  # (256, D)
        seen = weights > 0  # min and max from the counts: a reduction over (N, 3) pixels is slow
        lo, hi = values[np.argmax(seen, axis=0), 0], values[255 - np.argmax(seen[::-1], axis=0), 0]
    else:
        values, weights = np.sort(batch, axis=0), np.ones((n, d), dtype=np.int64)  # (N, D)
        lo, hi = values[0], values[-1]
    if pixels and d > 1:  # LeRobot's float32 means over (N, 3) pixels add row after row: so do per-channel
        columns = np.ascontiguousarray(batch.T)  # cumulative sums, the same roundings, 3x faster
        mean = np.array([np.cumsum(c)[-1] for c in columns]) / np.float32(n)
        mean_sq = np.array([np.cumsum(c * c)[-1] for c in columns]) / np.float32(n)
    else:
        mean, mean_sq = batch.mean(axis=0), (batch ** 2).mean(axis=0)  # as LeRobot computes them
    stats = {"min": lo, "max": hi, "mean": mean, "std": np.sqrt(np.maximum(0, mean_sq - mean ** 2)),
             "count": np.array([sample_count])}
    reached = np.cumsum(weights, axis=0)  # samples <= values[k]
    start, stop = lo - 1e-10, hi + 1e-10
    flat = start == stop  # a constant dimension: all its edges are the one value
    # LeRobot's bin edges, (D, BINS + 1). One np.linspace over several dimensions rounds like the per-dimension calls
    # only while none of them is flat (a zero step switches linspace to another formula for all of them).
    edges = np.repeat(start[:, None], BINS + 1, axis=1)
    edges[~flat] = np.linspace(start[~flat], stop[~flat], BINS + 1, axis=1)
    cols = np.arange(d)

    def below(e: np.ndarray) -> np.ndarray:  # (Q, D) edges -> how many samples lie below each
        return np.where(values[None] < e[:, None, :], weights[None], 0).sum(axis=1).astype(np.float64)

    targets = np.array(DEFAULT_QUANTILES) * n  # (Q,) LeRobot's target counts
    first = (reached[None] < np.ceil(targets)[:, None, None]).sum(axis=1)  # (Q, D) the sample reaching each target ...
    sample = values[first, cols]
    idx = np.stack([np.searchsorted(edges[j], sample[:, j], side="right") for j in range(d)], axis=1) - 1
    idx = np.minimum(idx, BINS - 1)  # ... and its histogram bin (the last bin holds its right edge)
    left, right = edges[cols, idx], edges[cols, np.minimum(idx + 1, BINS)]
    before = below(left)  # LeRobot's cumulative count before the bin and through it
    upto = np.where(idx == BINS - 1, float(n), below(right))
    inside = upto - before
    value = left + np.divide(targets[:, None] - before, inside, out=np.zeros_like(inside), where=inside > 0) * (right - left)
    quantiles = np.where(idx == 0, edges[:, 0], np.where(inside > 0, value, left))  # (Q, D)
    edge = (idx == 0) | (inside == 0)  # LeRobot returns a bin edge there (its dtype), else an interpolation (float64)
    for key, row, row_edge in zip((f"q{int(q * 100):02d}" for q in DEFAULT_QUANTILES), quantiles, edge):
        stats[key] = row.astype(edges.dtype if row_edge.all() else np.float64)  # the dtype np.array gives LeRobot's list
    return _reshape_stats_by_axis(stats, axis, keepdims, array.shape)


def episode_stats(columns: dict[str, np.ndarray], features: dict) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's `compute_episode_stats` of an episode in memory (cameras as (T, H, W, 3) uint8 frames, not files):
    the frames LeRobot samples, channel first, in [0, 1]; the other features per dimension."""
    stats = {}
    for key, data in columns.items():
        if features[key]["dtype"] in ("image", "video"):
            sampled = np.stack([auto_downsample_height_width(data[i].transpose(2, 0, 1))  # (S, 3, h, w)
                                for i in sample_indices(len(data))])
            image = feature_stats(sampled, axis=(0, 2, 3), keepdims=True)
            stats[key] = {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in image.items()}
        elif features[key]["dtype"] not in ("string", "language"):
            stats[key] = feature_stats(data, axis=0, keepdims=data.ndim == 1)
    return stats


class BatchMetadata(LeRobotDatasetMetadata):
    """LeRobot's metadata of a dataset being written, with two costs of LeRobot's taken out:
    - `info.json` and `stats.json` are written once, by `finalize`, instead of after every episode (the two files
      re-serialised cost 8 ms an episode here, the time to simulate two frames). Nothing reads them before then: a
      batch is published only once it is finalized.
    - a resumed dataset loads only the last row of its episodes table (where to continue), not every episodes file
      through `datasets` (0.3-0.7 s a batch here, growing with each batch the dataset holds). So `episodes` holds that
      row only: this is a writer's view; read a dataset with LeRobotDataset."""

    def _load_metadata(self) -> None:
        self.info = load_info(self.root)
        check_version_compatibility(self.repo_id, self._version, CODEBASE_VERSION)
        self.tasks = load_tasks(self.root) if self.total_tasks > 0 else None
        self.stats = load_stats(self.root)
        self.episodes = None
        if self.total_episodes > 0:  # LeRobot's writer reads episodes[-1] only: the last row of the last file
            last = sorted((self.root / EPISODES_DIR).glob("chunk-*/file-*.parquet"))[-1]
            table = pq.read_table(last)
            self.episodes = [{k: v for k, v in table.slice(table.num_rows - 1).to_pylist()[0].items()
                              if not k.startswith("stats/")}]

    def save_episode(self, episode_index: int, episode_length: int, episode_tasks: list[str], episode_stats: dict,
                     episode_metadata: dict) -> None:
        """LeRobot's `save_episode` (lerobot 0.6.1) less its two file writes: the episode's row of the episodes table
        (buffered by LeRobot), the counts in `info`, the running stats."""
        self._written = True
        self._save_episode_metadata({"episode_index": episode_index, "tasks": episode_tasks, "length": episode_length,
                                     **episode_metadata, **flatten_dict({"stats": episode_stats})})
        self.info.total_episodes += 1
        self.info.total_frames += episode_length
        self.info.total_tasks = len(self.tasks)
        self.info.splits = {"train": f"0:{self.info.total_episodes}"}
        self.stats = aggregate_stats([self.stats, episode_stats]) if self.stats is not None else episode_stats

    def finalize(self) -> None:
        if getattr(self, "_written", False) and not getattr(self, "_finalized", False):  # (also from __del__)
            write_info(self.info, self.root)
            if self.stats is not None:
                write_stats(self.stats, self.root)
        super().finalize()


class EpisodeWriter:
    """Appends whole episodes to the LeRobot image dataset at `root`: a new one, or (`resume`) the one there, whose
    files it never rewrites (its data go to a new file after the last one)."""

    def __init__(self, root: Path, repo_id: str, fps: int, feature_spec: dict, robot_type: str, resume: bool,
                 file_mb: int | None = None):
        """`file_mb`: LeRobot's `data_files_size_in_mb` of a new dataset (None: LeRobot's default; a resumed one keeps
        its own)."""
        if any(ft["dtype"] == "video" for ft in feature_spec.values()):
            raise ValueError("EpisodeWriter writes image datasets; video datasets go through LeRobot's writer")
        if resume:
            self.meta = BatchMetadata(repo_id, root=root)
        else:
            self.meta = BatchMetadata.create(repo_id, fps, feature_spec, robot_type=robot_type, root=root,
                                             use_videos=False, data_files_size_in_mb=file_mb)
        self.root = Path(root)
        # LeRobot's schema, with the `datasets` features its reader expects in the parquet metadata
        self.schema = get_hf_features_from_features(self.meta.features).arrow_schema
        self._pq_writer: pq.ParquetWriter | None = None
        self._file_start = self.meta.total_frames  # first frame of the data file being written
        if self.meta.total_episodes > 0:  # resumed: a new data file after the last episode's
            last = self.meta.episodes[-1]
            self.chunk, self.file = update_chunk_file_indices(last["data/chunk_index"], last["data/file_index"],
                                                              self.meta.chunks_size)
        else:
            self.chunk, self.file = 0, 0

    def add(self, episode) -> None:
        """Append one episode (an EpisodeRecord: images, state, action, env_state, task, goal; its PNG frames if
        encoded already)."""
        meta, t = self.meta, len(episode.action)
        index, start = meta.total_episodes, meta.total_frames
        meta.save_episode_tasks([episode.task])
        columns = {
            IMAGE_KEY: episode.images, STATE_KEY: episode.state, ACTION_KEY: episode.action, ENV_KEY: episode.env_state,
            "timestamp": np.arange(t) / meta.fps, "frame_index": np.arange(t),  # float64 for the stats, as LeRobot's
            "episode_index": np.full(t, index), "index": np.arange(start, start + t),
            "task_index": np.full(t, meta.get_task_index(episode.task)),
        }
        if GOAL_KEY in meta.features:  # the goal camera: one picture, every frame
            columns[GOAL_KEY] = np.broadcast_to(episode.goal, episode.images.shape)
        if INTENDED_KEY in meta.features:
            columns[INTENDED_KEY] = episode.intended
        columns = {key: columns[key] for key in meta.features}  # LeRobot's column (and stats) order
        images = [key for key, ft in meta.features.items() if ft["dtype"] == "image"]
        stats = episode_stats(columns, meta.features)
        self._write(columns, images, t, episode.png)
        meta.save_episode(index, t, [episode.task], stats, {
            "data/chunk_index": self.chunk, "data/file_index": self.file,
            "dataset_from_index": start, "dataset_to_index": start + t})

    def _write(self, columns: dict[str, np.ndarray], images: list[str], t: int, frames: list[bytes] | None) -> None:
        """The episode's rows as one row group of the current data file (a new file once it would be too big);
        `frames`: the camera's PNG bytes, if encoded already."""
        path = self.root / self.meta.data_path.format(chunk_index=self.chunk, file_index=self.file)
        if self._pq_writer is not None:
            written = self.meta.total_frames - self._file_start
            size = get_file_size_in_mb(path)
            if size + size / written * t >= self.meta.data_files_size_in_mb:
                self._pq_writer.close()
                self._pq_writer, self._file_start = None, self.meta.total_frames
                self.chunk, self.file = update_chunk_file_indices(self.chunk, self.file, self.meta.chunks_size)
                path = self.root / self.meta.data_path.format(chunk_index=self.chunk, file_index=self.file)
        arrays = []
        for key, field in zip(self.schema.names, self.schema):
            value = columns[key]
            if key in images:
                if key == GOAL_KEY:  # one picture
                    encoded = [png(value[0])] * t
                else:
                    encoded = frames if frames is not None else [png(frame) for frame in value]
                names = [f"frame-{i:06d}.png" for i in range(t)]  # what LeRobot's embedded images keep as their path
                arrays.append(pa.StructArray.from_arrays([pa.array(encoded, pa.binary()), pa.array(names, pa.string())],
                                                         fields=list(field.type)))
            elif pa.types.is_fixed_size_list(field.type):
                flat = pa.array(np.ascontiguousarray(value).reshape(-1), field.type.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, field.type.list_size))
            else:
                arrays.append(pa.array(np.asarray(value).reshape(t), field.type))
        table = pa.Table.from_arrays(arrays, schema=self.schema)
        if self._pq_writer is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._pq_writer = pq.ParquetWriter(path, schema=self.schema, compression="snappy", use_dictionary=True)
        self._pq_writer.write_table(table)

    def finalize(self) -> None:
        """Close the data file and flush LeRobot's episode metadata: only then is the dataset readable."""
        if self._pq_writer is not None:
            self._pq_writer.close()
            self._pq_writer = None
        self.meta.finalize()
