"""`gvf view`: log one episode of a gvf dataset to Rerun, in lerobot-dataset-viz's conventions.

Same entity paths and timelines as `lerobot-dataset-viz` (`frame_index`, `timestamp`; the camera under its
feature key, `action` and `state` as scalar series named by the dataset's features; `timestamp` as a duration
from the episode's start), plus what a gvf dataset adds: the gripper (opening, reflex, holding), the objects in
3-D as their own boxes, capsules and cylinders at the privileged poses, and grasp events as a log.
"""

from __future__ import annotations

import time
from pathlib import Path
from urllib.parse import quote

import numpy as np

from gvf_data.dataset import IMAGE_KEY, DatasetError, episode_infos, open_dataset
from gvf_data.env import ACTION_NAMES, STATE_NAMES, env_slots
from gvf_data.tools import get_object


def blueprint():
    import rerun.blueprint as rrb
    import rerun as rr

    return rrb.Blueprint(rrb.Grid(
        rrb.Spatial2DView(origin=IMAGE_KEY, name="camera"),
        rrb.Spatial3DView(origin="world", name="objects at their privileged poses"),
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

    viewer_url = start_recording(f"{ds.repo_id}/episode_{episode}", blueprint(), save, web, web_port)

    rr.log("world/table", rr.Boxes3D(centers=[[0, 0, -0.01]], half_sizes=[[0.28, 0.22, 0.01]], colors=[[160, 150, 135]]), static=True)
    objects = {i: f"world/objects/{i}_{name}" for i, name in enumerate(labels) if name}
    for i, path in objects.items():
        log_shape(path, labels[i])
    # The series' names travel with the data, so any view of them (not only the blueprint's) shows dx, dy, ...
    rr.log("action", rr.SeriesLines(names=list(ACTION_NAMES)), static=True)
    rr.log("state", rr.SeriesLines(names=list(STATE_NAMES)), static=True)
    rr.log("events", rr.TextLog(f"episode {episode}: tools {info['tools']}, items {info['items']}, source {info['source']}, seed {info['seed']}"), static=True)
    was_closed, was_holding = False, False
    for index in range(start, stop):
        item = ds[index]
        frame = int(item["frame_index"])
        rr.set_time("frame_index", sequence=frame)
        rr.set_time("timestamp", duration=float(item["timestamp"]))  # seconds from the start, not a date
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
        for i in np.flatnonzero(present):  # the slot's pose: x, y, z and MuJoCo's quaternion (w, x, y, z)
            if i in objects:
                w, x, y, z = slots[i, 4:8]
                rr.log(objects[i], rr.Transform3D(translation=slots[i, 1:4], quaternion=rr.Quaternion(xyzw=[x, y, z, w])))
        rr.log("world/fingertip", rr.Points3D([state[:3]], radii=0.01, colors=[[255, 60, 60]], labels=["fingertip"]))
    serve_until_interrupted(viewer_url)
    return save


def log_shape(path: str, name: str) -> None:
    """An object's parts (boxes, capsules, cylinders, spheres: MuJoCo sizes) as static children of `path`, in the object's
    frame; the object's pose is logged on `path` each frame. A name the registry does not know shows as a ball."""
    import rerun as rr

    try:
        parts = get_object(name).parts
    except KeyError:
        rr.log(f"{path}/part0", rr.Ellipsoids3D(half_sizes=[[0.012] * 3], labels=[name], fill_mode="solid"), static=True)
        return
    for j, part in enumerate(parts):
        where = f"{path}/part{j}"
        rr.log(where, rr.Transform3D(translation=part.pos, mat3x3=part.rotation()), static=True)
        colour, label = [[int(255 * c) for c in part.rgba]], [name] if j == 0 else None
        if part.type == "box":
            shape = rr.Boxes3D(half_sizes=[part.size], colors=colour, labels=label, fill_mode="solid")
        elif part.type == "capsule":  # rerun's capsule runs from its origin along +z; MuJoCo's is centred
            radius, half = part.size
            shape = rr.Capsules3D(lengths=[2 * half], radii=[radius], translations=[[0, 0, -half]], colors=colour, labels=label)
        elif part.type == "cylinder":
            radius, half = part.size
            shape = rr.Cylinders3D(lengths=[2 * half], radii=[radius], colors=colour, labels=label, fill_mode="solid")
        else:
            shape = rr.Ellipsoids3D(half_sizes=[[part.size[0]] * 3], colors=colour, labels=label, fill_mode="solid")
        rr.log(where, shape, static=True)


def start_recording(name: str, blueprint, save: Path | None, web: bool, web_port: int) -> str | None:
    """A Rerun recording that goes to the `save` file (.rrd) or to a locally served web viewer; returns the
    viewer's address when serving. The address names the recording's gRPC server in `?url=`: the bare port opens
    Rerun's welcome screen with no recording in it."""
    import rerun as rr

    rr.init(name, spawn=False, default_blueprint=blueprint)
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rr.save(save, default_blueprint=blueprint)
        return None
    if not web:
        return None
    uri = rr.serve_grpc(default_blueprint=blueprint)  # a served recording ignores rr.init's blueprint
    rr.serve_web_viewer(open_browser=False, web_port=web_port, connect_to=uri)
    return f"http://localhost:{web_port}/?url={quote(uri, safe='')}"


def serve_until_interrupted(viewer_url: str | None) -> None:
    """Keep the web viewer (and the recording's server) up until Ctrl-C; nothing to do for a saved file."""
    if viewer_url is None:
        return
    print(f"serving the Rerun web viewer on {viewer_url} (Ctrl-C to stop)", flush=True)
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


def flow_image(motion: np.ndarray, scale: float = 8.0) -> np.ndarray:
    """(2, H, W) displacement in pixels -> (H, W, 3) uint8: hue is the direction, brightness the length (full at `scale` px)."""
    import cv2

    dx, dy = motion
    mag, ang = cv2.cartToPolar(dx.astype(np.float32), dy.astype(np.float32), angleInDegrees=True)
    hsv = np.zeros((*dx.shape, 3), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(255 * mag / scale, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def log_prediction(checkpoint: Path, root: Path, episode: int, save: Path | None = None, web: bool = False,
                   web_port: int = 9090) -> Path | None:
    """Predict an episode's first sequence from its context frames and all its actions; log truth, prediction, the
    designated-pixel map, and what each transformation does (flow images, CDNA kernels) with its mask."""
    import rerun as rr
    import rerun.blueprint as rrb
    import torch

    from gvf_data.camera import Camera
    from gvf.pipelines.train_predictor import load_predictor, min_frames, sequence_batch, track_targets
    from gvf.pipelines.training import load_episodes

    model = load_predictor(checkpoint).cpu()
    cfg = model.config
    ep = load_episodes((Path(root),), 1)
    if not 0 <= episode < len(ep.starts):
        raise DatasetError(f"episode {episode} does not exist; {root} holds episodes 0..{len(ep.starts) - 1}")
    start, length = int(ep.starts[episode]), int(ep.ends[episode] - ep.starts[episode])
    if length < min_frames(cfg):
        raise DatasetError(f"episode {episode} has {length} frames; the predictor needs at least {min_frames(cfg)}")
    h, w = cfg.image_shape[1:]
    c = cfg.context_frames
    b = sequence_batch(ep, np.array([start]), cfg, "cpu", np.array([ep.ends[episode]]))
    frames = b["frames"][0]
    t = track_targets(ep, b["frames"], cfg, Camera.for_scene(h, w))  # the object point that moves most
    with torch.no_grad():
        out = model.rollout(b[IMAGE_KEY], b["observation.state"][:, 0], b["action"], pixel_maps=t["maps"], first_maps=t["first_maps"])
    names = model.candidate_names
    views = rrb.Blueprint(rrb.Vertical(
        rrb.Horizontal(rrb.Spatial2DView(origin="truth", name="ground truth"), rrb.Spatial2DView(origin="prediction", name="prediction"),
                       rrb.Spatial2DView(origin="pixel_map", name="designated-pixel map")),
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"transform/{n}", name=n) for n in names])))
    viewer_url = start_recording(f"prediction/{Path(root).name}/episode_{episode}", views, save, web, web_port)
    truth = ep.images[frames]
    track = np.concatenate([np.full((c, 2), np.nan), t["truth"][0]])  # the point's true position per frame (after the context)
    for i in range(cfg.sequence_length):
        rr.set_time("model_step", sequence=i)
        rr.log("truth/image", rr.Image(truth[i]))
        if i >= c:
            rr.log("truth/point", rr.Points2D([track[i]], radii=1.0, colors=[[0, 255, 0]]))
            img = (out.images[0, i - 1].clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
            rr.log("prediction/image", rr.Image(img))
            rr.log("pixel_map/image", rr.Image(heatmap(out.pixel_maps[0, i - c, 0].numpy())))
            rr.log("pixel_map/true_point", rr.Points2D([track[i]], radii=1.0, colors=[[0, 255, 0]]))
        else:
            rr.log("prediction/image", rr.Image(truth[i]))  # context frames are given, not predicted
            rr.log("pixel_map/image", rr.Image(heatmap(t["maps"][0, 0].numpy())))
        if i >= 1:  # what produced frame i: each candidate's motion (hue = direction) and its mask
            for j, n in enumerate(names):
                if j < model.num_candidates:
                    rr.log(f"transform/{n}/motion", rr.Image(flow_image(out.motion[0, i - 1, j].numpy())))
                rr.log(f"transform/{n}/mask", rr.Image(heatmap(out.masks[0, i - 1, j].numpy())))
            if out.kernels is not None:
                for j in range(out.kernels.shape[2]):
                    rr.log(f"transform/cdna_{j}/kernel", rr.Image(heatmap(out.kernels[0, i - 1, j].numpy())))
    serve_until_interrupted(viewer_url)
    return save
