"""`gvf eval`: run methods on the task suite and score them with the one metric (gvf_data.tasks.evaluate).

Methods are a registry; each names the trained models it needs:
    gvf         CEM guided by the proposal model (iteration 0), ranked with the learned predictor (--predictor: the points
                predictor or the paper's video model, whichever the folder holds)
    vmpc        plain visual MPC: Gaussian CEM with the same predictor
    gvf-video   gvf with the paper's video predictor (--predictor-video), its own row beside the points predictor's
    imitation   the goal-image-conditioned proposal network, sampled and executed (no predictor)
    gvf-nodemo  guided CEM with a predictor trained on random data only
    oracle      guided CEM with the sim-oracle predictor (separates planning from prediction failures)
    oracle-vmpc Gaussian CEM with the sim oracle: plain visual MPC with perfect predictions
    oracle-hand Gaussian CEM with the sim oracle, the tools taken out of the scene: what the hand alone can do
    scripted    the privileged scripted demonstrator (the upper reference)

Results are cached per method and task in OUT/runs/<method>.jsonl, so an interrupted evaluation resumes
at the next task; OUT/report.json, OUT/table.md and OUT/chart.png hold the paper-style table.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from gvf_data.dataset import DatasetError, write_atomic
from gvf_data.env import EnvConfig, TabletopEnv, world_differences
from gvf_data.seeds import named_seed, stream
from gvf_data.tasks import TaskInstance, TaskSpec, evaluate, goal_image, scene_hash, without_tools
from gvf.pipelines.demonstrator import ScriptedDemonstrator
from gvf.pipelines.sources import chunk_agent
from gvf.policies.cem import CEMConfig
from gvf.policies.factory import PREDICTOR, VIDEO_PREDICTOR, ModelError, load_model, model_folder, planning_predictor
from gvf.policies.mpc import MPCConfig, VisualMPC


HELD_ACTIONS = 3
"""Control steps a Gaussian CEM sample holds each action by default: visual_foresight's 3, one model step of the
lean predictor. (The learned predictor takes every control action, so this is the planner's choice, not the model's.)"""


def action_repeat_for(horizon: int, given: int | None = None) -> int:
    """The planner's action repeat: `given`, else HELD_ACTIONS where it divides the horizon, else 1 (any horizon plans)."""
    if given is not None:
        return given
    return HELD_ACTIONS if horizon % HELD_ACTIONS == 0 else 1


@dataclass(frozen=True)
class EvalSetup:
    """The trained models and planner settings the learned methods use."""

    proposal: Path | None = None
    """Action proposal model (gvf train proposal --out)."""
    imitation: Path | None = None
    """Imitation baseline (gvf train imitation --out)."""
    predictor: Path | None = None
    """Predictor trained with demo and on-policy data (gvf train predictor --out): the points or the video kind."""
    predictor_nodemo: Path | None = None
    """Predictor trained on random data only (for gvf-nodemo)."""
    lerobot_policy: Path | None = None
    """A LeRobot policy trained by lerobot-train on gvf demos (its --output_dir or a pretrained_model folder)."""
    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(CEMConfig(action_repeat=action_repeat_for(CEMConfig.horizon))))
    """CEM and replanning settings (the paper's M = 100, H = 21, 3 iterations by default)."""
    oracle_samples: int | None = None
    """CEM samples for the oracle (physics is ~10 ms per predicted step; None: as mpc)."""
    oracle_iterations: int | None = None
    """CEM iterations for the oracle (None: as mpc)."""
    predictor_video: Path | None = None
    """The paper's video predictor (gvf train predictor --kind video), for the gvf-video row."""
    oracle_timestep: float | None = None
    """Physics step (s) of the oracle's rollouts (None: the world's own, 0.002; at 0.004 they take 0.58 of the time and
    the planner solves fewer runs, docs/experiments/oracle_cost.md); the world the plan is executed in keeps its
    own."""


class Models:
    """Loads each model once per evaluation."""

    def __init__(self, setup: EvalSetup):
        self.setup, self.cache = setup, {}

    def get(self, name: str):
        if name not in self.cache:
            path = getattr(self.setup, name)
            if path is None:
                raise ValueError(f"this method needs --{name.replace('_', '-')} DIR (the --out of gvf train)")
            if name == "lerobot_policy":
                from gvf.policies.lerobot_agent import load_lerobot_policy

                self.cache[name] = load_lerobot_policy(path)
                return self.cache[name]
            kind = {"predictor": PREDICTOR, "predictor_nodemo": PREDICTOR, "predictor_video": VIDEO_PREDICTOR,
                    "imitation": "gvf_imitation"}.get(name, "gvf_proposal")
            try:
                self.cache[name] = load_model(path, kind)
            except ModelError as e:
                raise DatasetError(f"--{name.replace('_', '-')}: {e}") from None
        return self.cache[name]


def _mpc(predictor: str | None, guided: bool) -> Callable:
    """A VisualMPC builder: the learned `predictor` (None: the sim oracle), proposal-guided or Gaussian."""

    def build(task, env, rng, models: Models, record: bool = False):
        setup, cfg = models.setup, models.setup.mpc
        if predictor is None:
            from gvf.policies.oracle_predictor import SimOraclePredictor

            pred = SimOraclePredictor(env, timestep=setup.oracle_timestep)
            # a coarser oracle ranks; the world's own physics rechecks its best plans (--oracle-recheck)
            exact = SimOraclePredictor(env) if setup.oracle_timestep and cfg.recheck else None
            samples = setup.oracle_samples or cfg.cem.samples
            # elites follow a smaller sample count (the same rule as --samples), rather than refusing an option not given
            cfg = replace(cfg, cem=replace(cfg.cem, samples=samples, iterations=setup.oracle_iterations or cfg.cem.iterations,
                                           elites=min(cfg.cem.elites, samples)))
        else:
            exact = None
            pred = planning_predictor(models.get(predictor))
            trained_on, scene = tuple(pred.config.image_shape[1:]), (env.config.scene.height, env.config.scene.width)
            if trained_on != scene:
                raise ValueError(f"--{predictor.replace('_', '-')} was trained on {trained_on[0]}x{trained_on[1]} images; "
                                 f"the scene renders {scene[0]}x{scene[1]}")
            if cfg.cem.horizon % pred.config.action_repeat:
                raise ValueError(f"--horizon {cfg.cem.horizon} must be a multiple of the predictor's action_repeat "
                                 f"({pred.config.action_repeat}): it predicts one frame per {pred.config.action_repeat} actions")
        if not guided:
            cfg = replace(cfg, cem=replace(cfg.cem, proposal_share=0.0))
        return VisualMPC(task, env, rng, pred, cfg, models.get("proposal") if guided else None, record=record, exact=exact)

    return build


@dataclass(frozen=True)
class Method:
    """A registered way of acting in a task."""

    name: str
    """Registry name (the value of --method)."""
    description: str
    """One line for listings."""
    build: Callable
    """(task, env, rng, models, record=False) -> the acting policy (`act(obs)`; optional `done`, `close`)."""
    needs: tuple[str, ...] = ()
    """EvalSetup fields it needs (trained models)."""
    hand_only: bool = False
    """Play the task with its tools taken out of the scene (the control for 'does this task need a tool?')."""


METHODS: dict[str, Method] = {m.name: m for m in [
    Method("gvf", "guided visual foresight: proposal-guided CEM with the learned video predictor", _mpc("predictor", True),
           ("proposal", "predictor")),
    Method("vmpc", "visual MPC: Gaussian CEM with the learned video predictor", _mpc("predictor", False), ("predictor",)),
    Method("imitation", "goal-conditioned imitation: the proposal network given the goal image, sampled and executed",
           lambda task, env, rng, models, record=False: chunk_agent(models.get("imitation"), rng, goal_image(task, env), task, env), ("imitation",)),
    Method("gvf-nodemo", "proposal-guided CEM with a predictor trained on random data only", _mpc("predictor_nodemo", True),
           ("proposal", "predictor_nodemo")),
    Method("gvf-video", "proposal-guided CEM with the paper's video predictor", _mpc("predictor_video", True),
           ("proposal", "predictor_video")),
    Method("oracle", "proposal-guided CEM with the sim-oracle predictor (perfect predictions)", _mpc(None, True), ("proposal",)),
    Method("oracle-vmpc", "Gaussian CEM with the sim-oracle predictor (plain visual MPC with perfect predictions)", _mpc(None, False)),
    Method("oracle-hand", "Gaussian CEM with the sim oracle and the tools taken out of the scene (what the hand alone does)",
           _mpc(None, False), hand_only=True),
    Method("lerobot", "a LeRobot policy (ACT, Diffusion, ...) trained by lerobot-train on gvf data, acting on the camera and state",
           lambda task, env, rng, models, record=False: _lerobot_agent(models.get("lerobot_policy"), rng, goal_image(task, env)),
           ("lerobot_policy",)),
    Method("scripted", "the privileged scripted demonstrator (upper reference)",
           lambda task, env, rng, models, record=False: ScriptedDemonstrator(task, env, rng)),
]}


def _lerobot_agent(loaded, rng: np.random.Generator, goal: np.ndarray):
    from gvf.policies.lerobot_agent import LeRobotAgent

    return LeRobotAgent(loaded, rng, goal)


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    return METHODS[name]


def check_setup(methods: list[str], setup: EvalSetup) -> None:
    """Every model the methods need is given, exists, and was trained in the world the evaluation simulates
    (EnvConfig()): a model from another camera or action scale would be scored on inputs it never saw."""
    here = EnvConfig().record()
    for name in methods:
        for need in get_method(name).needs:
            path = getattr(setup, need)
            flag = "--policy" if need == "lerobot_policy" else "--" + need.replace("_", "-")
            if path is None:
                raise ValueError(f"method {name} needs {flag} DIR (the --out of {'lerobot-train' if need == 'lerobot_policy' else 'gvf train'})")
            try:
                folder = model_folder(path)
            except ModelError as e:
                raise DatasetError(f"{flag}: {e}") from None
            info = folder / "train_info.json"  # gvf models record their datasets' world; older ones and LeRobot's do not
            record = json.loads(info.read_text()) if info.exists() else {}
            trained_in = record.get("world")
            diffs = world_differences(trained_in, here) if trained_in is not None else []
            if diffs:
                raise DatasetError(f"{flag} {path} was trained in another world than this evaluation simulates "
                                   f"({'; '.join(diffs[:4])}: the model's vs here)")
            if need == "proposal" and setup.mpc.near_grasp > 1 and info.exists() and not record.get("grasp_weight"):
                raise ValueError(f"--near-grasp {setup.mpc.near_grasp} keeps the samples nearest the proposal's grasp head, and "
                                 f"--proposal {path} has none (trained with --grasp-weight 0): train one with the default recipe, or give "
                                 f"--near-grasp 1 (or --preset paper, the paper's planner)")


def run_seed(spec: TaskSpec, s: int) -> int:
    """The seed of run s of a task: fixed by the task's name, so runs do not depend on the suite's order."""
    return named_seed(spec.name, s)


@dataclass
class Played:
    """One run: its score, the policy that acted (with whatever it recorded) and every observation."""

    result: dict
    policy: object
    observations: list


def play(task: TaskInstance, method: Method, seed: int, env: TabletopEnv, models: Models, record: bool = False) -> Played:
    """Run `method` on `task` in `env` until the step budget is spent or the policy is done."""
    task = without_tools(task) if method.hand_only else task
    obs = env.reset(task.layout, task.allowed_region)
    policy = method.build(task, env, stream(seed, "planner"), models, record=record)
    tools = [i for i, o in enumerate(task.layout.objects) if o.spec.kind == "tool"]
    tools_start = env.object_positions()[tools, :2]  # (n_tools, 2): a tool pushed along the table is used, not grasped
    observations, steps, grasp_step = [obs], 0, None
    try:
        for steps in range(1, task.steps + 1):
            obs = env.step(policy.act(obs))
            observations.append(obs)
            if grasp_step is None and env.tool_lifted:
                grasp_step = steps  # when the executed plan first lifted the tool
            if getattr(policy, "done", False):
                break
    finally:
        if hasattr(policy, "close"):  # the oracle's planner owns simulators of its own
            policy.close()
    moved = np.linalg.norm(env.object_positions()[tools, :2] - tools_start, axis=1)  # (n_tools,) m
    result = {**evaluate(env.object_positions(), task), "steps": steps, "tool_grasped": env.tool_lifted,
              "tool_grasp_step": grasp_step, "tool_moved_cm": round(100 * float(moved.max()), 2) if tools else 0.0}
    if hasattr(policy, "replans"):  # a planner: how often it planned (the row divides its time by these)
        result["replans"] = policy.replans
    return Played(result, policy, observations)


def run_task(task: TaskInstance, method: Method, seed: int, env: TabletopEnv | None = None, models: Models | None = None) -> dict:
    """One run of `method` on `task`: the final metric, steps used and whether the tool was grasped."""
    own = env is None
    env = env or TabletopEnv(EnvConfig())
    try:
        return play(task, method, seed, env, models or Models(EvalSetup())).result
    finally:
        if own:
            env.close()


def evaluate_suite(specs: list[TaskSpec], method: str, seeds: int = 1, progress: Callable[[int, int], None] | None = None,
                   overrides: Callable[[TaskInstance, TabletopEnv], TaskInstance] | None = None, setup: EvalSetup | None = None,
                   cache: Path | None = None, workers: int = 1, backend: str = "local", ray_address: str | None = None) -> dict:
    """Every task x seed; per task the mean distance (cm) and success rate, then overall numbers per split.

    With `cache` (a .jsonl file) each finished task is appended there and skipped when found again. With `workers` > 1
    the task x seed runs are spread over that many processes (one torch thread each), or with `backend` "ray" over that
    many Ray actors (on a local Ray, or the cluster at `ray_address`); a run depends only on its task and seed, so the
    rows are those of one process.
    """
    if seeds <= 0:
        raise ValueError(f"--seeds must be a positive number of runs per task, got {seeds}")
    if not 1 <= workers <= 64:
        raise ValueError(f"--workers must be between 1 and 64 processes, got {workers}")
    if backend not in ("local", "ray"):
        raise KeyError(f"unknown backend {backend!r}; valid backends: local, ray")
    if ray_address is not None and backend != "ray":
        raise ValueError(f"--ray-address is for --backend ray (got --backend {backend})")
    m = get_method(method)
    setup = setup or EvalSetup()
    check_setup([method], setup)
    key = setup_key(method, setup)
    done_rows = {}
    for row in read_cache(cache) if cache is not None else []:
        if row.get("setup") == key:  # results of other models or planner settings are not reused
            done_rows[(row["task"], row["seeds"], row.get("scene"))] = row
    t0, rows = time.time(), {}
    tasks = {spec.name: spec.instance() for spec in specs}
    for spec in specs:  # a task drawn anew (other code) runs anew
        if overrides is None and (row := done_rows.get((spec.name, seeds, scene_hash(tasks[spec.name])))) is not None:
            rows[spec.name] = row
    todo = [spec for spec in specs if spec.name not in rows]
    runs: dict[str, list] = {spec.name: [None] * seeds for spec in todo}  # per task: (result, seconds) of each seed

    def ran(spec: TaskSpec, s: int, run: tuple[dict, float]) -> None:
        """Keep seed s's run; once a task has all its seeds, make (and cache) its row."""
        runs[spec.name][s] = run
        if any(r is None for r in runs[spec.name]):
            return
        rows[spec.name] = row = task_row(spec, tasks[spec.name], runs.pop(spec.name), seeds, key)
        if cache is not None and overrides is None:
            append_row(cache, row)
        if progress:
            progress(len(rows), len(specs))

    if progress and rows:
        progress(len(rows), len(specs))
    jobs = [(spec, s) for spec in todo for s in range(seeds)]
    if backend == "ray" and jobs and overrides is None:
        for (spec, s), run in runs_on_ray(jobs, method, setup, workers, ray_address):
            ran(spec, s, run)
    elif workers > 1 and len(jobs) > 1 and overrides is None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        n = min(workers, len(jobs))
        with ProcessPoolExecutor(n, mp.get_context("spawn"), _eval_worker, (method, setup, n)) as pool:
            futures = {pool.submit(_eval_run, spec, s): (spec, s) for spec, s in jobs}
            for future in as_completed(futures):
                ran(*futures[future], future.result())
    else:
        models, env = Models(setup), TabletopEnv(EnvConfig())
        try:
            for spec, s in jobs:
                task = tasks[spec.name]
                if overrides is not None:
                    env.reset(task.layout, task.allowed_region)
                    task = overrides(task, env)
                ran(spec, s, timed_run(task, m, run_seed(spec, s), env, models))
        finally:
            env.close()
    return summarize(method_label(method, setup), seeds, [rows[spec.name] for spec in specs], time.time() - t0)


class RayEvalWorker:
    """A Ray actor: one evaluation worker (its models and world made once), running task x seed runs by index."""

    def __init__(self, method: str, setup: EvalSetup, workers: int):
        _eval_worker(method, setup, workers)

    def run(self, spec: TaskSpec, s: int) -> tuple[dict, float]:
        return _eval_run(spec, s)


def runs_on_ray(jobs: list[tuple[TaskSpec, int]], method: str, setup: EvalSetup, workers: int, address: str | None):
    """Yield ((spec, seed), (result, seconds)) as Ray actors finish the runs: `workers` actors on a local Ray started
    for this evaluation, or on the cluster at `address` (its nodes need the gvf package and the model folders at the
    same paths). A run that fails ends the evaluation naming it; the tasks finished before it stay cached."""
    import ray

    from gvf.pipelines.collect_ray import check_reachable, connect

    if address is not None:
        check_reachable(address)
    started_here = connect(address, workers)
    actors = []
    try:
        actor = ray.remote(num_cpus=1, max_restarts=0)(RayEvalWorker)
        n = min(workers, len(jobs))
        actors = [actor.remote(method, setup, n) for _ in range(n)]  # (on a cluster each node's cores are shared alike)
        waiting, running = list(reversed(jobs)), {}  # popped from the end: suite order

        def hand_out(a: int) -> None:
            if waiting:
                job = waiting.pop()
                running[actors[a].run.remote(*job)] = (a, job)

        for a in range(len(actors)):
            hand_out(a)
        while running:
            (ref,), _ = ray.wait(list(running), num_returns=1)
            a, job = running.pop(ref)
            result = ray.get(ref)  # a failed run raises here, naming the task
            hand_out(a)
            yield job, result
    finally:
        for a in actors:
            ray.kill(a)
        if started_here:
            ray.shutdown()


def timed_run(task: TaskInstance, method: Method, seed: int, env: TabletopEnv, models: Models) -> tuple[dict, float]:
    """One run's result and its wall time (s)."""
    started = time.time()
    result = run_task(task, method, seed, env, models)
    return result, time.time() - started


_WORKER: dict = {}  # an evaluation worker's method, models and world, made once per process (_eval_worker)


def _eval_worker(method: str, setup: EvalSetup, workers: int = 1) -> None:
    """Start one of `workers` evaluation workers: it dies with its parent, uses one torch thread (side-by-side torch
    processes oversubscribe the cores otherwise) and its share of the cores for the sim oracle, and loads the models once."""
    import torch

    from gvf.pipelines.collect import die_with_parent
    from gvf.policies import oracle_predictor

    die_with_parent()

    torch.set_num_threads(1)
    oracle_predictor.THREADS = max(1, (os.cpu_count() or 1) // workers)
    _WORKER.update(method=get_method(method), models=Models(setup), env=TabletopEnv(EnvConfig()))


def _eval_run(spec: TaskSpec, s: int) -> tuple[dict, float]:
    return timed_run(spec.instance(), _WORKER["method"], run_seed(spec, s), _WORKER["env"], _WORKER["models"])


def task_row(spec: TaskSpec, task: TaskInstance, runs: list[tuple[dict, float]], seeds: int, key: str) -> dict:
    """A task's row of the report from its runs (result, seconds)."""
    results, seconds = [r for r, _ in runs], sum(t for _, t in runs)
    row = {"task": spec.name, "split": spec.split, "family": task.family, "tool": spec.tool, "seeds": seeds,
           "mean_distance_cm": round(float(np.mean([r["mean_distance_cm"] for r in results])), 2),
           "success_rate": round(float(np.mean([r["success"] for r in results])), 3),
           "tool_grasped": round(float(np.mean([r["tool_grasped"] for r in results])), 3), "runs": results,
           "seconds": round(seconds, 1), "setup": key, "scene": scene_hash(task), "start_distance_cm": start_distance(task)}
    replans = sum(r.get("replans", 0) for r in results)
    if replans:  # the task's run time over its replans: planning is nearly all of a planner's time
        row["seconds_per_replan"] = round(seconds / replans, 2)
    return row


def append_row(cache: Path, row: dict) -> None:
    """One line per task: a kill loses at most the tasks in progress."""
    cache.parent.mkdir(parents=True, exist_ok=True)
    cut = cache.exists() and cache.stat().st_size and not cache.read_bytes().endswith(b"\n")
    with open(cache, "a") as f:
        f.write(("\n" if cut else "") + json.dumps(row) + "\n")  # end a line a kill cut short first


def method_label(method: str, setup: EvalSetup) -> str:
    """The name a method's rows carry in the report, the table and the chart: for a LeRobot policy its own type (act,
    diffusion, ...), so that two stock policies stand side by side; the method's name otherwise."""
    if method == "lerobot" and setup.lerobot_policy is not None:
        return json.loads((model_folder(setup.lerobot_policy) / "config.json").read_text())["type"]
    return method


def read_cache(path: Path) -> list[dict]:
    """The rows of a `gvf eval` cache (OUT/runs/METHOD.jsonl), oldest first; a line cut short by a kill is skipped
    (that task simply runs again)."""
    rows = []
    for line in (path.read_text().splitlines() if path.exists() else []):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def method_rows(out: Path, method: str) -> dict[str, dict]:
    """The last cached row per task of `gvf eval --out OUT --method METHOD`, by task name."""
    return {row["task"]: row for row in read_cache(Path(out) / "runs" / f"{method}.jsonl")}


def complete_marker(out: Path, method: str) -> Path:
    """The file `gvf eval --out OUT` writes once a method has run on the whole suite (the pipeline's stage check)."""
    return Path(out) / "runs" / f"{method}.complete"


def weights_hash(path: Path) -> str:
    """The model's identity: a hash of its weights (a model retrained into the same directory is another model)."""
    folder = model_folder(path)
    return hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()[:16]


LATER_MPC_FIELDS = {"to_budget": False, "recheck": 0}
"""MPCConfig fields added after results were cached, and their defaults (a run at the default is the run before)."""


def setup_key(method: str, setup: EvalSetup) -> str:
    """A short hash of what a method's results depend on: its models and the planner settings."""
    mpc = repr(setup.mpc)
    for name, default in LATER_MPC_FIELDS.items():  # left out at their defaults: earlier runs' caches stay valid
        if getattr(setup.mpc, name) == default:
            mpc = mpc.replace(f", {name}={default!r}", "")
    oracle = [setup.oracle_samples, setup.oracle_iterations] + ([setup.oracle_timestep] if setup.oracle_timestep else [])
    relevant = {"method": method, "mpc": mpc, "oracle": oracle,
                **{n: weights_hash(getattr(setup, n)) for n in get_method(method).needs}}
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:12]


def summarize(method: str, seeds: int, rows: list[dict], seconds: float) -> dict:
    splits = {}
    for split in sorted({r["split"] for r in rows}):
        sel = [r for r in rows if r["split"] == split]
        splits[split] = {"tasks": len(sel), "mean_distance_cm": round(float(np.mean([r["mean_distance_cm"] for r in sel])), 2),
                         "success_rate": round(float(np.mean([r["success_rate"] for r in sel])), 3),
                         "tool_grasped": round(float(np.mean([r["tool_grasped"] for r in sel])), 3)}
        timed = [r["seconds_per_replan"] for r in sel if "seconds_per_replan" in r]  # rows cached before it have none
        if timed:
            splits[split]["seconds_per_replan"] = round(float(np.mean(timed)), 2)
    return {"method": method, "seeds": seeds, "tasks": rows, "splits": splits,
            "mean_distance_cm": round(float(np.mean([r["mean_distance_cm"] for r in rows])), 2),
            "success_rate": round(float(np.mean([r["success_rate"] for r in rows])), 3), "seconds": round(seconds, 1)}


# ---- the paper's table -----------------------------------------------------------------------------

def start_distance(task: str | TaskInstance) -> float:
    """Mean distance (cm) of the designated objects to their goals before anything moves (doing nothing scores this);
    `task` a suite task's name or an instance."""
    from gvf_data.tasks import get_task

    task = get_task(task).instance() if isinstance(task, str) else task
    positions = np.array([[*o.xy, 0.0] for o in task.layout.objects])
    return evaluate(positions, task)["mean_distance_cm"]


def table_markdown(reports: list[dict]) -> str:
    """Average distance to goal (cm) per task and method, seen and novel apart, then mean and success rate.

    The `start` column is the distance before anything moves: what doing nothing scores."""
    methods = [r["method"] for r in reports]
    by = {r["method"]: {row["task"]: row for row in r["tasks"]} for r in reports}
    tasks = [row for row in reports[0]["tasks"]]
    lines = []
    for split in [s for s in ("seen", "novel", "choice", "custom") if any(t["split"] == s for t in tasks)]:
        title = {"seen": "Seen tools", "novel": "Novel tools", "choice": "Tool or no tool (same scene, 2 pieces / 1 piece)",
                 "custom": "Your own tools"}[split]
        lines += [f"### {title}: distance to goal (cm), lower is better", "",
                  "| task | start | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
        starts = []
        for t in (t for t in tasks if t["split"] == split):
            starts.append(t["start_distance_cm"] if "start_distance_cm" in t else start_distance(t["task"]))  # older rows: none
            cells = [f"{by[m][t['task']]['mean_distance_cm']:.1f}" for m in methods]
            if split == "choice":
                cells = [c + (" (tool)" if by[m][t["task"]]["tool_grasped"] >= 0.5 else " (hand)") for c, m in zip(cells, methods)]
            lines.append(f"| {t['task']} | {starts[-1]:.1f} | " + " | ".join(cells) + " |")
        agg = [r["splits"][split] for r in reports]
        lines.append(f"| **mean** | {np.mean(starts):.1f} | " + " | ".join(f"**{a['mean_distance_cm']:.1f}**" for a in agg) + " |")
        lines.append("| success (< 5 cm) | | " + " | ".join(f"{a['success_rate']:.0%}" for a in agg) + " |")
        lines.append("| tool grasped | | " + " | ".join(f"{a['tool_grasped']:.0%}" for a in agg) + " |")
        lines.append("")
    return "\n".join(lines)


def bar_chart(reports: list[dict], path: Path) -> None:
    """A bar chart like the paper's quantitative figure: mean distance per method, seen and novel side by side."""
    import cv2

    splits = [s for s in ("seen", "novel") if all(s in r["splits"] for r in reports)] or list(reports[0]["splits"])
    colours = [(180, 119, 31), (14, 127, 255), (44, 160, 44)]
    values = [[r["splits"][s]["mean_distance_cm"] for s in splits] for r in reports]
    top = max(1.0, max(max(v) for v in values)) * 1.15
    w, h, left, bottom, group = 120 * len(reports) + 120, 420, 70, 60, 120
    img = np.full((h, w, 3), 255, np.uint8)
    plot_h = h - bottom - 40
    step = next(s * 10**e for e in range(-1, 4) for s in (1, 2, 2.5, 5) if s * 10**e >= top / 6)  # a round tick step
    for tick in np.arange(0, top, step):
        y = int(h - bottom - tick / top * plot_h)
        cv2.line(img, (left, y), (w - 20, y), (225, 225, 225), 1)
        cv2.putText(img, f"{tick:g}", (left - 40, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    bar = (group - 30) // max(len(splits), 1)
    for i, (r, vals) in enumerate(zip(reports, values)):
        x0 = left + 15 + i * group
        for j, v in enumerate(vals):
            y = int(h - bottom - v / top * plot_h)
            cv2.rectangle(img, (x0 + j * bar, y), (x0 + (j + 1) * bar - 4, h - bottom), colours[j % 3], -1)
            cv2.putText(img, f"{v:.1f}", (x0 + j * bar, y - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, r["method"], (x0, h - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for j, s in enumerate(splits):
        cv2.rectangle(img, (left + 10 + j * 110, 12), (left + 24 + j * 110, 26), colours[j % 3], -1)
        cv2.putText(img, f"{s} tools", (left + 30 + j * 110, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "mean distance to goal (cm)", (left, h - 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    ok, png = cv2.imencode(".png", img)
    write_atomic(Path(path), png.tobytes())


def write_reports(reports: list[dict], out: Path, setup: EvalSetup, command: str) -> None:
    """OUT/report.json, OUT/table.md and OUT/chart.png (each written atomically)."""
    out = Path(out)
    meta = {"command": command, "setup": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(setup).items() if k != "mpc"},
            "mpc": {"replan_every": setup.mpc.replan_every, "temperature": setup.mpc.temperature,
                    "near_grasp": setup.mpc.near_grasp, "to_budget": setup.mpc.to_budget, "recheck": setup.mpc.recheck,
                    **vars(setup.mpc.cem)}}
    write_atomic(out / "report.json", json.dumps({"meta": meta, "methods": reports}, indent=2, default=str).encode())
    write_atomic(out / "table.md", (f"Made by `{command}`\n\n" + table_markdown(reports)).encode())
    bar_chart(reports, out / "chart.png")
