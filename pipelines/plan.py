"""`gvf plan --task NAME --method M`: run one task and log everything the planner did to Rerun.

Timeline `step` (control steps). Entities:
    camera/image, camera/goal, camera/designated   the real frames, goal pixels and tracked designated pixels
    prediction/image, prediction/pixel_map         the best sequence's predicted video and designated-pixel map
    camera/predicted                               (the points predictor) where it says the designated pixels go
                                                   from the latest replan, at the step each frame predicts
    plan/iteration_<i>/costs                       every CEM iteration's sample costs (sorted), per replan
    plan/iteration_<i>/paths                       the samples' planned fingertip paths (cm, top view, from the
                                                   fingertips at the replan), coloured by cost rank: green best
    plan/iteration_<i>/elites                      the k lowest-cost paths the next Gaussian is fitted to (thick)
    plan/iteration_<i>/closes                      where a path brings the fingertips below the grasp reflex's
                                                   height (the fingers close: a grasp try), one point per path
    metrics/...                                    distance to goal per designated object, best predicted cost
"""

from __future__ import annotations

import numpy as np

from gvf_data.camera import Camera
from gvf_data.env import EnvConfig, TabletopEnv, env_slots
from gvf_data.tasks import TaskSpec, get_task, goal_distances, task_pixels
from gvf.pipelines.evaluate import EvalSetup, Models, check_setup, get_method, play, run_seed
from gvf.pipelines.recording import Sink, heatmap, serve_until_interrupted, start_recording


def blueprint(iterations: int):
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Vertical(
        rrb.Horizontal(rrb.Spatial2DView(origin="camera", name="what happened"),
                       rrb.Spatial2DView(origin="prediction/image", name="best predicted video"),
                       rrb.Spatial2DView(origin="prediction/pixel_map", name="designated-pixel map")),
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"plan/iteration_{i}/paths", name=f"CEM iteration {i}: planned paths")
                         for i in range(iterations)]),
        rrb.Horizontal(*[rrb.BarChartView(origin=f"plan/iteration_{i}/costs", name=f"iteration {i} costs (sorted)")
                         for i in range(iterations)], rrb.TimeSeriesView(origin="metrics", name="metrics")),
    ))


def plan_task(task: str | TaskSpec, method: str, setup: EvalSetup, sink: Sink, seed: int = 0) -> dict:
    """Run `method` on the task (a suite task's name, or a spec such as custom_task's) with recording on, log it, and
    return the run's result."""
    import rerun as rr

    m = get_method(method)
    check_setup([method], setup)
    spec = get_task(task) if isinstance(task, str) else task
    task_name, task = spec.name, spec.instance()
    env = TabletopEnv(EnvConfig())
    try:
        played = play(task, m, run_seed(spec, seed), env, Models(setup), record=True)
        camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
    finally:
        env.close()
    _, goals = task_pixels(task, camera)
    plans = getattr(played.policy, "plans", [])
    iterations = max((len(result.samples) for _, _, result, _ in plans), default=0)  # the oracle may run fewer
    viewer_url = start_recording(f"plan/{task_name}/{method}", blueprint(iterations), sink)
    rr.log("camera/goal", rr.Points2D(goals, radii=1.2, colors=[[255, 220, 0]], labels=["goal"] * len(goals)), static=True)
    rr.log("events", rr.TextLog(f"{task_name}: {task.family} with {task.tool.name if task.tool else 'no tool'}; method {method}"),
           static=True)
    for t, obs in enumerate(played.observations):
        rr.set_time("step", sequence=t)
        rr.log("camera/image", rr.Image(obs.image))
        positions = _object_positions(env_slots(obs.env_state), task, env.config)  # privileged, for the metric only
        for d, dist in enumerate(goal_distances(positions, task)):
            rr.log(f"metrics/distance_cm/object_{d}", rr.Scalars(float(dist)))  # goal_distances is in cm already
    for step, designated, result, prediction in plans:
        rr.set_time("step", sequence=step)
        rr.log("camera/designated", rr.Points2D(designated, radii=1.2, colors=[[0, 255, 0]]))
        rr.log("metrics/best_predicted_cost", rr.Scalars(float(result.best_cost)))
        fingertips = played.observations[step].state[:3]
        for i, (samples, costs) in enumerate(zip(result.samples, result.costs)):
            order = np.argsort(costs)
            rr.log(f"plan/iteration_{i}/costs", rr.BarChart(costs[order]))
            paths, closes = planned_paths(samples[order], fingertips, env.config)
            view = lambda xy: 100 * xy * [1, -1]  # cm, image-like: +y up
            shade = np.linspace(0, 1, len(order))[:, None]
            colours = (np.array([[40, 220, 60]]) * (1 - shade) + np.array([[200, 60, 60]]) * shade).astype(np.uint8)
            rr.log(f"plan/iteration_{i}/paths", rr.LineStrips2D(list(view(paths)), colors=colours, radii=0.05))
            k = min(setup.mpc.cem.elites, len(order))
            rr.log(f"plan/iteration_{i}/elites", rr.LineStrips2D(list(view(paths[:k])), colors=[[255, 255, 255]], radii=0.15))
            tried = np.flatnonzero(closes >= 0)
            rr.log(f"plan/iteration_{i}/closes", rr.Points2D(view(paths[tried, closes[tried]]), radii=0.4, colors=colours[tried],
                                                              labels=[f"rank {r}" for r in tried]))
        if prediction.images is None:  # a predictor of points alone (policies/points.py): drawn over the camera
            for j in range(prediction.points.shape[1]):
                rr.set_time("step", sequence=step + j + 1)
                rr.log("camera/predicted", rr.Points2D(prediction.points[0, j], radii=1.0, colors=[[255, 40, 40]]))
            continue
        frames_per_step = max(1, prediction.pixel_maps.shape[1])
        stride = max(1, len(result.best) // frames_per_step)  # control steps per predicted frame
        for j in range(prediction.images.shape[1]):
            rr.set_time("step", sequence=step + (j + 1) * stride)
            rr.log("prediction/image", rr.Image(prediction.images[0, j]))
            rr.log("prediction/pixel_map", rr.Image(heatmap(prediction.pixel_maps[0, j].sum(0))))
    rr.set_time("step", sequence=len(played.observations) - 1)
    rr.log("events", rr.TextLog(f"final: {played.result['mean_distance_cm']:.1f} cm mean distance, success {played.result['success']}, "
                                f"tool grasped {played.result['tool_grasped']}"))
    serve_until_interrupted(viewer_url)
    return played.result


def planned_paths(samples: np.ndarray, fingertips: np.ndarray, config: EnvConfig) -> tuple[np.ndarray, np.ndarray]:
    """Where (M, H, A) action sequences take the fingertips from `fingertips` (x, y, z), targets kept in the
    workspace as the env keeps them: (M, H + 1, 2) top-view paths (m) and (M,) the first step whose target is
    below the grasp reflex's height (the fingers close there), -1 where none is."""
    lo, hi = np.array(config.workspace).T
    targets = np.clip(fingertips[None, None, :3] + np.cumsum(samples[..., :3], axis=1), lo, hi)  # (M, H, 3)
    paths = np.concatenate([np.broadcast_to(fingertips[:2], (len(samples), 1, 2)), targets[..., :2]], axis=1)
    low = targets[..., 2] < config.reflex_close_height  # (M, H)
    return paths, np.where(low.any(1), low.argmax(1) + 1, -1)


def _object_positions(slots: np.ndarray, task, config: EnvConfig) -> np.ndarray:
    """Layout-ordered (n, 3) object positions from environment_state slots (tools first, then items)."""
    tools = [i for i, o in enumerate(task.layout.objects) if o.spec.kind == "tool"]
    items = [i for i, o in enumerate(task.layout.objects) if o.spec.kind != "tool"]
    out = np.zeros((len(task.layout.objects), 3))
    for k, i in enumerate(tools):
        out[i] = slots[k, 1:4]
    for k, i in enumerate(items):
        out[i] = slots[config.max_tools + k, 1:4]
    return out
