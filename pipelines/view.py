"""`gvf view`: log one episode of a gvf dataset to Rerun, in lerobot-dataset-viz's conventions.

Same entity paths and timelines as `lerobot-dataset-viz` (`frame_index`, `timestamp`; the camera under its
feature key, `action` and `state` as scalar series), plus what a gvf dataset adds: the gripper (opening,
reflex, holding), the privileged object positions in 3-D with their names, and grasp events as a log.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from gvf_data.dataset import IMAGE_KEY, DatasetError, episode_infos, open_dataset
from gvf_data.env import ACTION_NAMES, STATE_NAMES, env_slots


def blueprint():
    import rerun.blueprint as rrb
    import rerun as rr

    return rrb.Blueprint(rrb.Grid(
        rrb.Spatial2DView(origin=IMAGE_KEY, name="camera"),
        rrb.Spatial3DView(origin="world", name="privileged object positions"),
        rrb.TimeSeriesView(origin="action", name="action", overrides={"action": rr.SeriesLines(names=list(ACTION_NAMES))}),
        rrb.TimeSeriesView(origin="state", name="state", overrides={"state": rr.SeriesLines(names=list(STATE_NAMES))}),
        rrb.TimeSeriesView(origin="gripper", name="gripper"),
        rrb.TextLogView(origin="events", name="grasp events"),
    ))


def log_episode(root: Path, episode: int, save: Path | None = None, web: bool = False, web_port: int = 9090) -> Path | None:
    """Log episode `episode` of the dataset at `root`; write `save` (.rrd) or serve the web viewer."""
    import rerun as rr

    ds = open_dataset(root)
    if not 0 <= episode < ds.num_episodes:
        raise DatasetError(f"episode {episode} does not exist; {root} holds episodes 0..{ds.num_episodes - 1}")
    info = episode_infos(root)[episode]
    start = int(ds.meta.episodes["dataset_from_index"][episode])
    stop = int(ds.meta.episodes["dataset_to_index"][episode])
    names = ds.features["observation.environment_state"]["names"]
    n_tool_slots = sum(1 for n in names if n.startswith("tool") and n.endswith(".present"))
    labels = info["tools"] + [""] * (n_tool_slots - len(info["tools"])) + info["items"]

    start_recording(f"{ds.repo_id}/episode_{episode}", blueprint(), save, web, web_port)

    rr.log("world/table", rr.Boxes3D(centers=[[0, 0, -0.01]], half_sizes=[[0.28, 0.22, 0.01]], colors=[[160, 150, 135]]), static=True)
    rr.log("events", rr.TextLog(f"episode {episode}: tools {info['tools']}, items {info['items']}, source {info['source']}, seed {info['seed']}"), static=True)
    was_closed, was_holding = False, False
    for index in range(start, stop):
        item = ds[index]
        frame = int(item["frame_index"])
        rr.set_time("frame_index", sequence=frame)
        rr.set_time("timestamp", timestamp=float(item["timestamp"]))
        image = (item[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        rr.log(IMAGE_KEY, rr.Image(image))
        state, action = item["observation.state"].numpy(), item["action"].numpy()
        rr.log("action", rr.Scalars(action))
        rr.log("state", rr.Scalars(state))
        env = item["observation.environment_state"].numpy()
        closed, holding = bool(env[0] > 0.5), bool(env[1] > 0.5)
        rr.log("gripper/opening", rr.Scalars(float(state[4])))
        rr.log("gripper/reflex_closed", rr.Scalars(float(closed)))
        rr.log("gripper/holding", rr.Scalars(float(holding)))
        if closed != was_closed:
            rr.log("events", rr.TextLog(f"frame {frame}: reflex {'closed' if closed else 'opened'} at z = {state[2] * 100:.1f} cm"))
        if holding != was_holding:
            rr.log("events", rr.TextLog(f"frame {frame}: {'lifted an object' if holding else 'released'}", level="WARN" if holding else "INFO"))
        was_closed, was_holding = closed, holding
        slots = env_slots(env)
        present = slots[:, 0] > 0.5
        rr.log("world/objects", rr.Points3D(slots[present, 1:4], radii=0.012,
                                            labels=[labels[i] if i < len(labels) else f"slot{i}" for i in np.flatnonzero(present)]))
        rr.log("world/fingertip", rr.Points3D([state[:3]], radii=0.01, colors=[[255, 60, 60]], labels=["fingertip"]))
    serve_until_interrupted(web and save is None, web_port)
    return save


def start_recording(name: str, blueprint, save: Path | None, web: bool, web_port: int) -> None:
    """A Rerun recording that goes to the `save` file (.rrd) or to a locally served web viewer."""
    import rerun as rr

    rr.init(name, spawn=False, default_blueprint=blueprint)
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rr.save(save, default_blueprint=blueprint)
    elif web:
        uri = rr.serve_grpc()
        rr.serve_web_viewer(open_browser=False, web_port=web_port, connect_to=uri)


def serve_until_interrupted(serving: bool, web_port: int) -> None:
    if not serving:
        return
    print(f"serving the Rerun web viewer on http://localhost:{web_port} (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass


def heatmap(prob: np.ndarray) -> np.ndarray:
    """(H, W) probability map -> (H, W, 3) uint8 image, scaled to its maximum (visible however spread it is)."""
    import cv2

    scaled = (255 * prob / max(float(prob.max()), 1e-12)).astype(np.uint8)
    return cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)[..., ::-1].copy()


def log_prediction(checkpoint: Path, root: Path, episode: int, save: Path | None = None, web: bool = False,
                   web_port: int = 9090) -> Path | None:
    """Predict an episode's first sequence from its context frames and all its actions; log truth, prediction and maps."""
    import rerun as rr
    import rerun.blueprint as rrb
    import torch

    from gvf_data.camera import Camera
    from pipelines.eval_predictor import object_pixels, tracked_point
    from pipelines.train_predictor import load_predictor, sequence_batch, span
    from pipelines.training import load_episodes
    from policies.warp import point_maps

    model = load_predictor(checkpoint).cpu()
    cfg = model.config
    ep = load_episodes((Path(root),), 1)
    if not 0 <= episode < len(ep.starts):
        raise DatasetError(f"episode {episode} does not exist; {root} holds episodes 0..{len(ep.starts) - 1}")
    start, length = int(ep.starts[episode]), int(ep.ends[episode] - ep.starts[episode])
    if length < span(cfg):
        raise DatasetError(f"episode {episode} has {length} frames; the predictor's sequences need {span(cfg)}")
    h, w = cfg.image_shape[1:]
    camera = Camera.for_scene(h, w)
    c = cfg.context_frames
    frames = start + cfg.action_repeat * np.arange(cfg.sequence_length)
    pix, present = object_pixels(ep.env_state[frames], camera)  # (T, K, 2)
    k = int(tracked_point(pix[None], present[None], c)[0][0])  # track the object point that moves most
    maps = point_maps(pix[None, c - 1, k][:, None], h, w)  # (1, 1, H, W)
    first = point_maps(pix[None, 0, k][:, None], h, w)  # where the point is in the first frame
    b = sequence_batch(ep, np.array([start]), cfg, "cpu")
    with torch.no_grad():
        out = model.rollout(b[IMAGE_KEY], b["observation.state"][:, 0], b["action"], pixel_maps=maps, first_maps=first)
    views = rrb.Blueprint(rrb.Horizontal(rrb.Spatial2DView(origin="truth", name="ground truth"),
                                         rrb.Spatial2DView(origin="prediction", name="prediction"),
                                         rrb.Spatial2DView(origin="pixel_map", name="designated-pixel map")))
    start_recording(f"prediction/{Path(root).name}/episode_{episode}", views, save, web, web_port)
    truth = ep.images[frames]
    for t in range(cfg.sequence_length):
        rr.set_time("model_step", sequence=t)
        rr.log("truth/image", rr.Image(truth[t]))
        rr.log("truth/point", rr.Points2D([pix[t, k]], radii=1.0, colors=[[0, 255, 0]]))
        if t >= c:
            img = (out.images[0, t - 1].clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
            rr.log("prediction/image", rr.Image(img))
            rr.log("pixel_map/image", rr.Image(heatmap(out.pixel_maps[0, t - c, 0].numpy())))
            rr.log("pixel_map/true_point", rr.Points2D([pix[t, k]], radii=1.0, colors=[[0, 255, 0]]))
        else:
            rr.log("prediction/image", rr.Image(truth[t]))  # context frames are given, not predicted
            rr.log("pixel_map/image", rr.Image(heatmap(maps[0, 0].numpy())))
    serve_until_interrupted(web and save is None, web_port)
    return save
