"""`gvf view`: log one episode of a gvf dataset to Rerun, in lerobot-dataset-viz's conventions.

Same entity paths and timelines as `lerobot-dataset-viz` (`frame_index`, `timestamp`; the camera under its
feature key, `action` and `state` as scalar series named by the dataset's features; `timestamp` as a duration
from the episode's start), plus what a gvf dataset adds: the gripper (opening, reflex, holding), the objects in
3-D as their own boxes, capsules and cylinders at the privileged poses, and grasp events as a log; for a task's
episodes (demonstrations) its goal pixels and the designated pieces' pixels on the camera image, the planner's view
of the task; for noise-injected demos (DART) the intended actions beside the executed ones (`action/intended`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gvf_data.camera import Camera
from gvf_data.constants import ACTION_KEY, ACTION_NAMES, ENV_KEY, IMAGE_KEY, INTENDED_KEY, STATE_KEY, STATE_NAMES
from gvf_data.dataset import DatasetError, episode_infos, open_dataset
from gvf_data.env import env_slots
from gvf_data.tasks import designated_track
from gvf_data.tools import get_object
from gvf.pipelines.recording import Sink, flow_image, heatmap, serve_until_interrupted, start_recording


def blueprint():
    import rerun.blueprint as rrb
    import rerun as rr

    return rrb.Blueprint(rrb.Grid(
        rrb.Spatial2DView(origin=IMAGE_KEY, name="camera"),
        rrb.Spatial3DView(origin="world", name="objects at their privileged poses"),
        rrb.TimeSeriesView(origin="action", name="action", overrides={ACTION_KEY: rr.SeriesLines(names=list(ACTION_NAMES))}),
        rrb.TimeSeriesView(origin="state", name="state", overrides={"state": rr.SeriesLines(names=list(STATE_NAMES))}),
        rrb.TimeSeriesView(origin="gripper", name="gripper"),
        rrb.TextLogView(origin="events", name="grasp events"),
    ))


def log_episode(root: Path, episode: int, sink: Sink) -> Path | None:
    """Log episode `episode` of the dataset at `root` to the sink; returns the .rrd written, if any."""
    import rerun as rr

    ds = open_dataset(root)
    if not 0 <= episode < ds.num_episodes:
        raise DatasetError(f"episode {episode} does not exist; {root} holds episodes 0..{ds.num_episodes - 1}")
    info = episode_infos(root)[episode]
    start = int(ds.meta.episodes["dataset_from_index"][episode])
    stop = int(ds.meta.episodes["dataset_to_index"][episode])
    names = ds.features[ENV_KEY]["names"]
    n_tool_slots = sum(1 for n in names if n.startswith("tool") and n.endswith(".present"))
    labels = info["tools"] + [""] * (n_tool_slots - len(info["tools"])) + info["items"]

    viewer_url = start_recording(f"{ds.repo_id}/episode_{episode}", blueprint(), sink)

    rr.log("world/table", rr.Boxes3D(centers=[[0, 0, -0.01]], half_sizes=[[0.28, 0.22, 0.01]], colors=[[160, 150, 135]]), static=True)
    objects = {i: f"world/objects/{i}_{name}" for i, name in enumerate(labels) if name}
    for i, path in objects.items():
        log_shape(path, labels[i])
    # The series' names travel with the data, so any view of them (not only the blueprint's) shows dx, dy, ...
    rr.log("action", rr.SeriesLines(names=list(ACTION_NAMES)), static=True)
    rr.log("state", rr.SeriesLines(names=list(STATE_NAMES)), static=True)
    intended = INTENDED_KEY in ds.features
    if intended:
        rr.log("action/intended", rr.SeriesLines(names=[f"{n} (intended)" for n in ACTION_NAMES]), static=True)
    items = [ds[i] for i in range(start, stop)]  # read once: the task's pixels need the whole episode's poses first
    task, track = info.get("task"), None
    if task is not None:  # the goals stay put; the designated pieces are followed through the privileged poses
        h, w = ds.features[IMAGE_KEY]["shape"][:2]
        rr.log(f"{IMAGE_KEY}/goals", rr.Points2D(task["goal_pixels"], radii=1.5, colors=[[60, 220, 60]],
                                                 labels=[f"goal {j}" for j in range(len(task["goal_pixels"]))]), static=True)
        env_states = np.stack([item[ENV_KEY].numpy() for item in items])  # (T, E)
        track = designated_track(env_states, task["designated_world"], Camera.for_scene(h, w))  # (T, K, 2)
    rr.log("events", rr.TextLog(f"episode {episode}: tools {info['tools']}, items {info['items']}, source {info['source']}, seed {info['seed']}"), static=True)
    was_closed, was_holding = False, False
    for t, item in enumerate(items):
        frame = int(item["frame_index"])
        rr.set_time("frame_index", sequence=frame)
        rr.set_time("timestamp", duration=float(item["timestamp"]))  # seconds from the start, not a date
        image = (item[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        rr.log(IMAGE_KEY, rr.Image(image))
        state, action = item[STATE_KEY].numpy(), item[ACTION_KEY].numpy()
        rr.log("action", rr.Scalars(action))
        if intended:
            rr.log("action/intended", rr.Scalars(item[INTENDED_KEY].numpy()))
        rr.log("state", rr.Scalars(state))
        if track is not None:
            rr.log(f"{IMAGE_KEY}/designated", rr.Points2D(track[t], radii=1.5, colors=[[255, 140, 0]]))
        env = item[ENV_KEY].numpy()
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
    return sink.save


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


def log_prediction(checkpoint: Path, root: Path, episode: int, sink: Sink) -> Path | None:
    """Predict an episode's first sequence from its context frames and all its actions; log truth, prediction, the
    designated-pixel map, and what each transformation does (flow images, CDNA kernels) with its mask."""
    import rerun as rr
    import rerun.blueprint as rrb
    import torch

    from gvf_data.camera import Camera
    from gvf.pipelines.predictor_data import min_frames, sequence_batch, track_targets
    from gvf.policies.factory import PREDICTOR, load_model
    from gvf.pipelines.training import load_episodes

    model = load_model(checkpoint, PREDICTOR).cpu()
    cfg = model.config
    ep = load_episodes((Path(root),), 1)
    if not 0 <= episode < len(ep.starts):
        raise DatasetError(f"episode {episode} does not exist; {root} holds episodes 0..{len(ep.starts) - 1}")
    from gvf.policies.points import PointsModel

    if isinstance(model, PointsModel):
        return log_points_prediction(model, ep, root, episode, sink)
    start, length = int(ep.starts[episode]), int(ep.ends[episode] - ep.starts[episode])
    if length < min_frames(cfg):
        raise DatasetError(f"episode {episode} has {length} frames; the predictor needs at least {min_frames(cfg)}")
    h, w = cfg.image_shape[1:]
    c = cfg.context_frames
    b = sequence_batch(ep, np.array([start]), cfg, "cpu", np.array([ep.ends[episode]]))
    frames = b["frames"][0]
    t = track_targets(ep, b["frames"], cfg, Camera.for_scene(h, w))  # the object point that moves most
    with torch.no_grad():
        out = model.rollout(b[IMAGE_KEY], b[STATE_KEY][:, 0], b[ACTION_KEY], pixel_maps=t["maps"], first_maps=t["first_maps"])
    names = model.candidate_names
    views = rrb.Blueprint(rrb.Vertical(
        rrb.Horizontal(rrb.Spatial2DView(origin="truth", name="ground truth"), rrb.Spatial2DView(origin="prediction", name="prediction"),
                       rrb.Spatial2DView(origin="pixel_map", name="designated-pixel map")),
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"transform/{n}", name=n) for n in names])))
    viewer_url = start_recording(f"prediction/{Path(root).name}/episode_{episode}", views, sink)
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
    return sink.save


def log_points_prediction(model, ep, root: Path, episode: int, sink: Sink) -> Path | None:
    """The points predictor on an episode's first `horizon` steps, open-loop from its first frame: every item's predicted
    pixel (red) beside its tracked one (green) on the true frames, the commanded fingertips (blue), and the chance the
    hand holds a tool as a series."""
    import rerun as rr
    import rerun.blueprint as rrb
    import torch

    from gvf.pipelines.predictor_data import points_batch

    cfg = model.config
    start, end = int(ep.starts[episode]), int(ep.ends[episode])
    b = points_batch(ep, np.array([start]), np.array([end]), cfg.horizon, Camera.for_scene(*cfg.image_shape[1:]), "cpu")
    with torch.no_grad():
        out = model.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"])
    views = rrb.Blueprint(rrb.Vertical(rrb.Spatial2DView(origin="prediction", name="tracked (green) and predicted (red) points"),
                                       rrb.TimeSeriesView(origin="held", name="chance a tool is held")))
    viewer_url = start_recording(f"prediction/{Path(root).name}/episode_{episode}", views, sink)
    camera = Camera.for_scene(*cfg.image_shape[1:])
    valid = b["valid"][0].numpy()  # (T, D)
    tips = camera.project(np.c_[out.path[0, :, :2].numpy(), out.path[0, :, 2].numpy()])  # (T + 1, 2) the commanded fingertips
    for i in range(cfg.horizon + 1):
        rr.set_time("frame_index", sequence=i)
        rr.log("prediction/image", rr.Image(ep.images[min(start + i, end - 1)]))
        rr.log("prediction/fingertips", rr.Points2D([tips[i]], radii=1.0, colors=[[60, 120, 255]]))
        if i == 0:
            continue
        keep = valid[i - 1]
        rr.log("prediction/tracked", rr.Points2D(b["truth"][0, i - 1].numpy()[keep], radii=1.0, colors=[[0, 255, 0]]))
        rr.log("prediction/predicted", rr.Points2D(out.points[0, i - 1].numpy()[keep], radii=1.0, colors=[[255, 40, 40]]))
        rr.log("held", rr.Scalars(float(out.held[0, i - 1])))
    serve_until_interrupted(viewer_url)
    return sink.save
