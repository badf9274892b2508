"""The `gvf` command line (typer + rich): collect data, list objects, view episodes."""

from __future__ import annotations

import inspect
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Callable, Optional

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from gvf.cli.options import LazyGroup, Options, command

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Guided Visual Foresight: tool use from pixels.")
err = Console(stderr=True, soft_wrap=True)  # errors and paths are not re-wrapped: they stay copyable


def _fail(message: str) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(2)


def _user_errors():
    from gvf_data.dataset import DatasetError
    from gvf_data.tools import SpecError

    return (KeyError, ValueError, DatasetError, SpecError)


def _message(e: Exception) -> str:
    return e.args[0] if isinstance(e, KeyError) and e.args else str(e)


FAMILY = typer.Option(None, help="A task family (sweep, scrape, wipe, hook) drawn around --tool-spec: your own tool as the task's.")
TOOL_SPEC_TASK = typer.Option(None, "--tool-spec", help="With --family: your own tool (JSON/YAML, docs/world.md).")
SCENE_SEED = typer.Option(0, help="With --family: which scene of the family is drawn around the tool.")


def _custom_task(family, tool_spec, scene_seed, task=None):
    """The task of --family FAMILY --tool-spec FILE (None when neither is given); refused with a task name."""
    from gvf_data.tasks import custom_task
    from gvf_data.tools import load_tool_spec

    if family is None and tool_spec is None:
        return None
    if family is None or tool_spec is None:
        raise ValueError("--family and --tool-spec go together: a family's scene drawn around your tool")
    if task:
        raise ValueError(f"--task {task} is a suite task with its own tool; --family/--tool-spec make a task of your tool instead")
    return custom_task(family, load_tool_spec(tool_spec), scene_seed)


# Where `gvf view` and `gvf plan` send their recording (pipelines/recording.Sink)
WEB = typer.Option(False, help="Serve Rerun's web viewer locally (runs until Ctrl-C).")
WEB_PORT = typer.Option(9090, help="Port of the web viewer's page.")
GRPC_PORT = typer.Option(9876, help="Port of the gRPC server the web viewer reads the recording from.")
HOST = typer.Option("127.0.0.1", help="Address --web listens on (both servers): this machine only; 0.0.0.0 exposes it.")


def _sink(save, web, web_port, grpc_port, host):
    from gvf.pipelines.recording import Sink

    try:
        return Sink(save, web, web_port, grpc_port, host)
    except ValueError as e:
        _fail(str(e))


@app.command()
def collect(
    source: str = typer.Option(..., help="Data source: random, demo, demo_steady, demo_dart, proposal or planner."),
    episodes: int = typer.Option(..., help="Episodes the dataset holds at the end (a rerun resumes)."),
    root: Path = typer.Option(..., help="Dataset directory."),
    seed: int = typer.Option(0, help="Episode i depends only on (seed, i)."),
    objects: str = typer.Option("tools", help="Object set: tools, household or mixed."),
    tools: Optional[str] = typer.Option(None, help="Tool pool: train, novel, all, custom or NAME[,NAME...] (default train, or custom with --tool-spec)."),
    tool_spec: list[Path] = typer.Option([], help="A tool of your own (JSON/YAML, see docs/world.md); repeatable."),
    steps: int = typer.Option(30, help="Frames per episode."),
    height: int = typer.Option(48, help="Image height."),
    width: int = typer.Option(64, help="Image width."),
    video: bool = typer.Option(False, "--video/--images", help="Store frames as MP4 (lossy) or PNG images (exact)."),
    keep_failures: bool = typer.Option(False, help="demo: keep failed demonstrations (marked) instead of retrying."),
    policy: Optional[Path] = typer.Option(None, help="proposal, planner: the trained proposal (gvf train proposal --out DIR)."),
    predictor: Optional[Path] = typer.Option(None, help="planner: the trained predictor it ranks with (gvf train predictor --out DIR)."),
    workers: int = typer.Option(1, help="Processes simulating episodes in parallel (the same data whatever the number)."),
    backend: str = typer.Option("local", help="Where the workers run: local (processes) or ray (Ray actors)."),
    ray_address: Optional[str] = typer.Option(None, help="ray: a running cluster's address (default: a local Ray for this run)."),
    publish_every: int = typer.Option(50, help="Episodes per batch made readable while the dataset grows."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
):
    """Collect episodes into a crash-safe LeRobot dataset."""
    from gvf.pipelines.collect import Collection, CollectConfig, WorkerError

    try:
        pool = tools if tools is not None else ("custom" if tool_spec else "train")
        cfg = CollectConfig(source=source, episodes=episodes, root=root, seed=seed, objects=objects, tools=pool,
                            tool_specs=tuple(tool_spec), steps=steps, height=height, width=width, use_videos=video,
                            keep_failures=keep_failures, policy=policy, predictor=predictor, workers=workers, backend=backend,
                            ray_address=ray_address, publish_every=publish_every)
        collection = Collection(cfg)
    except (*_user_errors(), WorkerError) as e:  # WorkerError here: a --ray-address nothing answers at
        _fail(_message(e))
    with Progress(TextColumn("collect [bold]{task.fields[source]}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=as_json) as bar:
        task = bar.add_task("collect", total=episodes, source=source, completed=len(collection.journal.committed()))
        try:
            summary = collection.run(progress=lambda done, total: bar.update(task, completed=done))
        except WorkerError as e:
            bar.stop()
            _fail(str(e))
    if as_json:
        print(json.dumps(summary.__dict__))
    else:
        err.print(summary.line(), highlight=False)
        err.print(f"view an episode: gvf view --root {root} --episode 0 [--save FILE.rrd | --web]", highlight=False)


@app.command()
def view(
    root: Path = typer.Option(..., help="Dataset directory."),
    episode: int = typer.Option(0, help="Episode index."),
    save: Optional[Path] = typer.Option(None, help="Write a Rerun recording (.rrd) instead of viewing."),
    web: bool = WEB, web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT, host: str = HOST,
    predictor: Optional[Path] = typer.Option(None, help="Show this video predictor's prediction of the episode instead."),
):
    """Log one episode to Rerun: camera, state, action, gripper, object positions, grasp events (or a prediction of it)."""
    from gvf.pipelines.view import log_episode, log_prediction

    sink = _sink(save, web, web_port, grpc_port, host)
    try:
        if predictor is not None:
            out = log_prediction(predictor, root, episode, sink)
        else:
            out = log_episode(root, episode, sink)
    except _user_errors() as e:
        _fail(_message(e))
    if out is not None:
        err.print(f"wrote {out}; open it with: rerun {out}", highlight=False)


@app.command("objects")
def list_objects(kind: Optional[str] = typer.Option(None, help="tool, household or clutter."),
                 split: Optional[str] = typer.Option(None, help="train, novel (tools)."),
                 as_json: bool = typer.Option(False, "--json")):
    """List the registered tools, household items and clutter."""
    from gvf_data.tools import KINDS, REGISTRY, SPLITS

    if kind is not None and kind not in KINDS:
        _fail(f"unknown kind {kind!r}; valid: {', '.join(KINDS)}")
    if split is not None and split not in SPLITS:
        _fail(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    rows = [o for o in REGISTRY.values() if (kind is None or o.kind == kind) and (split is None or o.split == split)]
    if as_json:
        print(json.dumps([{"name": o.name, "kind": o.kind, "family": o.family, "split": o.split, "mass": o.mass} for o in rows]))
        return
    table = Table("name", "kind", "family", "split", "mass (kg)", "parts")
    for o in rows:
        table.add_row(o.name, o.kind, o.family, o.split, f"{o.mass:.3f}", str(len(o.parts)))
    Console().print(table)


tasks_app = typer.Typer(help="The evaluation task suite: list tasks, show one.", invoke_without_command=True)
app.add_typer(tasks_app, name="tasks")

DESIGNATED_HELP = "Designated pixel X,Y (column,row) of an object to move; repeatable, pairs with --goal."
GOAL_HELP = "Goal pixel X,Y for the designated object of the same position; repeatable."


def _goal_overrides(designated: list[str], goal: list[str]):
    """A function that replaces a task's goal by clicked pixels (None when none were given)."""
    if not designated and not goal:
        return None
    from gvf_data.camera import Camera
    from gvf_data.env import EnvConfig
    from gvf_data.tasks import parse_pixel, with_pixel_goals

    scene = EnvConfig().scene
    d = [parse_pixel(t, scene.height, scene.width, "designated") for t in designated]
    g = [parse_pixel(t, scene.height, scene.width, "goal") for t in goal]
    if len(d) != len(g):
        raise ValueError(f"give as many --goal as --designated (got {len(d)} and {len(g)})")
    return lambda task, env: with_pixel_goals(task, Camera.from_model(env.model, scene.height, scene.width), d, g)


@tasks_app.callback()
def tasks_list(ctx: typer.Context, suite: str = typer.Option("all", help="seen, novel, choice or all."),
               as_json: bool = typer.Option(False, "--json")):
    """List the tasks of a suite (name, split, family, tool) with the scripted demonstrator's and the hand-only
    oracle's measured success (gvf_data/suite_figures.json; '-' where the scene changed since)."""
    if ctx.invoked_subcommand is not None:
        return
    from gvf_data.tasks import suite as get_suite, suite_figures

    try:
        specs = get_suite(suite)
    except _user_errors() as e:
        _fail(_message(e))
    figures = suite_figures()
    if as_json:
        print(json.dumps([{"name": t.name, "split": t.split, "family": t.family, "tool": t.tool, "seed": t.seed,
                           "steps": t.steps, "scripted": figures.get(t.name, {}).get("scripted"),
                           "hand_only": figures.get(t.name, {}).get("hand_only")} for t in specs]))
        return
    def rate(name: str, who: str) -> str:
        f = figures.get(name, {}).get(who)
        return f"{f['success_rate']:.0%} of {f['seeds']}" if f else "-"

    table = Table()
    # the task's and the tool's names are what a user types: never cut, however narrow the terminal (piped output
    # counts as 80 columns); the other columns wrap
    table.add_column("name", no_wrap=True, min_width=max(len(t.name) for t in specs))
    for header in ("split", "family"):
        table.add_column(header)
    table.add_column("tool", no_wrap=True, min_width=max(len(t.tool or "-") for t in specs))
    for header in ("steps", "scripted solves", "hand alone solves"):
        table.add_column(header)
    for t in specs:
        table.add_row(t.name, t.split, "push (one object)" if t.drop_last else t.family, t.tool or "-", str(t.steps),
                      rate(t.name, "scripted"), rate(t.name, "hand_only"))
    Console().print(table)


@tasks_app.command("show")
def tasks_show(name: Optional[str] = typer.Argument(None, help="Task name (gvf tasks lists them); or --family with --tool-spec."),
               family: Optional[str] = FAMILY, tool_spec: Optional[Path] = TOOL_SPEC_TASK, scene_seed: int = SCENE_SEED,
               save: Path = typer.Option(..., help="PNG file to write."),
               scale: int = typer.Option(8, help="Upscaling of the 48x64 camera image."),
               designated: list[str] = typer.Option([], help=DESIGNATED_HELP),
               goal: list[str] = typer.Option([], help=GOAL_HELP)):
    """Render a task's first frame with its designated points and goal arrows."""
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import get_task
    from gvf.pipelines.task_view import save_task_image

    try:
        custom = _custom_task(family, tool_spec, scene_seed, name)
        if custom is None and name is None:
            raise ValueError("give a task NAME (gvf tasks lists them), or --family FAMILY --tool-spec FILE")
        name = name or custom.name
        task = (custom or get_task(name)).instance()
        override = _goal_overrides(designated, goal)
        if override is not None:
            env = TabletopEnv()
            env.reset(task.layout, task.allowed_region)
            task = override(task, env)
            env.close()
        if not 1 <= scale <= 16:
            raise ValueError(f"--scale must be between 1 and 16, got {scale}")
        out = save_task_image(task, save, scale)
    except _user_errors() as e:
        _fail(_message(e))
    err.print(f"wrote {out}: {name} ({task.family}, tool {task.tool.name if task.tool else 'none'}), "
              f"{len(task.designated)} designated object(s)", highlight=False)


eval_app = typer.Typer(help="Evaluate methods on the task suite (or a predictor: gvf eval predictor).", invoke_without_command=True)
app.add_typer(eval_app, name="eval")


def _setup(proposal, imitation, predictor, predictor_nodemo, samples, iterations, horizon, elites, replan_every,
           proposal_share, oracle_samples, oracle_iterations, lerobot_policy=None, temperature=None, action_repeat=None,
           near_grasp=None, to_budget=False, oracle_timestep=None, oracle_recheck=0, predictor_video=None, preset=None):
    from gvf_data.env import EnvConfig
    from gvf.pipelines.evaluate import EvalSetup, action_repeat_for
    from gvf.policies.oracle_predictor import rollout_config
    from gvf.policies.cem import CEMConfig
    from gvf.policies import mpc
    from gvf.policies.mpc import MPCConfig

    if preset not in (None, *PLANNER_PRESETS):
        raise KeyError(f"unknown planner preset {preset!r}; valid presets: {', '.join(PLANNER_PRESETS)}")
    # what was not given: the paper's value under --preset paper, else the config's default (the measured best)
    base = {"temperature": MPCConfig.temperature, "near_grasp": MPCConfig.near_grasp, "proposal_share": CEMConfig.proposal_share,
            **(mpc.PAPER if preset == "paper" else {})}
    temperature = base["temperature"] if temperature is None else temperature
    near_grasp = base["near_grasp"] if near_grasp is None else near_grasp
    proposal_share = base["proposal_share"] if proposal_share is None else proposal_share

    for flag, value in (("--samples", samples), ("--oracle-samples", oracle_samples)):
        if value is not None and value < 2:
            raise ValueError(f"{flag} must be at least 2 (CEM ranks samples), got {value}")
    for flag, value in (("--iterations", iterations), ("--oracle-iterations", oracle_iterations), ("--replan-every", replan_every),
                        ("--near-grasp", near_grasp)):
        if value is not None and value < 1:
            raise ValueError(f"{flag} must be at least 1, got {value}")
    cem = CEMConfig(samples=samples, horizon=horizon, iterations=iterations, elites=min(elites, samples), proposal_share=proposal_share,
                    action_repeat=action_repeat_for(horizon, action_repeat))
    if temperature <= 0:
        raise ValueError(f"--temperature must be positive, got {temperature}")
    if oracle_timestep is not None:
        rollout_config(EnvConfig(), oracle_timestep)  # refused here, before any run, if it cannot split a control step
    if oracle_recheck < 0:
        raise ValueError(f"--oracle-recheck must be a number of sequences >= 0, got {oracle_recheck}")
    if oracle_recheck and oracle_timestep is None:
        raise ValueError(f"--oracle-recheck {oracle_recheck} rechecks a coarser oracle's best plans at the world's own step: "
                         "give --oracle-timestep too (without it the oracle is exact already)")
    return EvalSetup(proposal, imitation, predictor, predictor_nodemo, lerobot_policy,
                     MPCConfig(cem, replan_every=replan_every, temperature=temperature, near_grasp=near_grasp, to_budget=to_budget,
                               recheck=oracle_recheck),
                     oracle_samples, oracle_iterations, predictor_video, oracle_timestep)


MODEL_HELP = "the --out of gvf train {}"
# The models and planner settings of gvf eval and gvf plan: declared once, used by both commands.
PROPOSAL = typer.Option(None, help=MODEL_HELP.format("proposal"))
IMITATION = typer.Option(None, help=MODEL_HELP.format("imitation"))
PREDICTOR = typer.Option(None, help=MODEL_HELP.format("predictor") + " (demo + on-policy data; the points or the video kind)")
PREDICTOR_NODEMO = typer.Option(None, help=MODEL_HELP.format("predictor") + " on random data only")
PREDICTOR_VIDEO = typer.Option(None, help=MODEL_HELP.format("predictor --kind video") + " (the paper's model, for gvf-video)")
LEROBOT_POLICY = typer.Option(None, "--policy", help="lerobot: a policy trained by lerobot-train (its --output_dir or a pretrained_model/).")
SAMPLES = typer.Option(100, help="CEM: sequences per iteration (M).")
ITERATIONS = typer.Option(3, help="CEM iterations.")
HORIZON = typer.Option(21, help="CEM: actions per sequence (H).")
ELITES = typer.Option(10, help="CEM: sequences the Gaussian is refit to.")
ACTION_REPEAT = typer.Option(None, help="CEM: control steps each Gaussian sample holds an action (default 3 where it divides --horizon, else 1).")
REPLAN_EVERY = typer.Option(3, help="Control steps executed between replans.")
PLANNER_PRESETS = ("paper",)  # --preset of gvf eval and gvf plan (policies/mpc.PAPER)
PLANNER_PRESET = typer.Option(None, "--preset", help="paper: the paper's planner where the defaults differ (temperature 1, "
                              "near-grasp 1, proposal share 0.5); options given still win.")
PROPOSAL_SHARE = typer.Option(None, help="Share of iteration-0 samples from the proposal (default 1; the paper's 0.5).")
TEMPERATURE = typer.Option(None, help="Sampling temperature of the proposal in iteration 0 (default 0.5; the paper's 1; below 1: "
                           "nearer its modes, docs/experiments/proposal.md).")
NEAR_GRASP = typer.Option(None, help="Draw K times the proposal samples of iteration 0 and keep those whose first descent lies "
                          "nearest the proposal's own grasp point (default 4; 1 = plain sampling, the paper's; "
                          "docs/experiments/ceiling.md).")
TO_BUDGET = typer.Option(False, "--to-budget", help="Score only the steps left in the task's budget: near the end the "
                         "horizon shrinks to min(H, steps left) (not in the paper; ~30 % less prediction on a 30-step task).")
ORACLE_SAMPLES = typer.Option(None, help="oracle*: CEM samples (physics is slow; default --samples; elites follow, as for --samples).")
ORACLE_ITERATIONS = typer.Option(None, help="oracle: CEM iterations (default --iterations).")
ORACLE_RECHECK = typer.Option(0, help="oracle*: with --oracle-timestep, re-predict the K best sequences of each replan "
                              "(and keeping still, the previous plan) at the world's own step and execute the best of them; 0 = off.")
ORACLE_TIMESTEP = typer.Option(None, help="oracle*: physics step (s) of the oracle's rollouts (default the world's 0.002; "
                               "0.004 takes 0.58 of the time and solves fewer runs, docs/experiments/oracle_cost.md).")


@eval_app.callback()
def eval_cmd(ctx: typer.Context,
             method: list[str] = typer.Option([], help="Method (repeatable): gvf, vmpc, imitation, gvf-nodemo, gvf-video, oracle, oracle-vmpc, oracle-hand, lerobot, scripted."),
             suite: str = typer.Option("all", help="seen, novel, choice or all."),
             task: list[str] = typer.Option([], help="Run only these tasks (repeatable)."),
             seeds: int = typer.Option(1, help="Runs per task."),
             designated: list[str] = typer.Option([], help=DESIGNATED_HELP),
             goal: list[str] = typer.Option([], help=GOAL_HELP),
             proposal: Optional[Path] = PROPOSAL, imitation: Optional[Path] = IMITATION, predictor: Optional[Path] = PREDICTOR,
             predictor_nodemo: Optional[Path] = PREDICTOR_NODEMO, predictor_video: Optional[Path] = PREDICTOR_VIDEO,
             lerobot_policy: Optional[Path] = LEROBOT_POLICY,
             samples: int = SAMPLES, iterations: int = ITERATIONS,
             horizon: int = HORIZON, elites: int = ELITES, replan_every: int = REPLAN_EVERY, proposal_share: Optional[float] = PROPOSAL_SHARE, temperature: Optional[float] = TEMPERATURE,
             action_repeat: Optional[int] = ACTION_REPEAT, near_grasp: Optional[int] = NEAR_GRASP, to_budget: bool = TO_BUDGET, preset: Optional[str] = PLANNER_PRESET,
             oracle_samples: Optional[int] = ORACLE_SAMPLES, oracle_iterations: Optional[int] = ORACLE_ITERATIONS,
             oracle_timestep: Optional[float] = ORACLE_TIMESTEP, oracle_recheck: int = ORACLE_RECHECK,
             family: Optional[str] = FAMILY, tool_spec: Optional[Path] = TOOL_SPEC_TASK, scene_seed: int = SCENE_SEED,
             out: Optional[Path] = typer.Option(None, help="Directory for report.json, table.md, chart.png and the per-task cache runs/."),
             workers: int = typer.Option(1, help="Processes (or Ray actors) the task x seed runs are spread over (the same results)."),
             backend: str = typer.Option("local", help="Where the workers run: local (processes) or ray (Ray actors)."),
             ray_address: Optional[str] = typer.Option(None, help="ray: a running cluster's address (default: a local Ray for this run)."),
             as_json: bool = typer.Option(False, "--json", help="Print the report as JSON.")):
    """Run methods on the task suite: per-task distance to goal (cm), mean and success rate, the paper's table."""
    if ctx.invoked_subcommand is not None:
        return
    from gvf_data.dataset import write_atomic
    from gvf_data.tasks import get_task, suite as get_suite
    from gvf.pipelines.evaluate import check_setup, complete_marker, evaluate_suite, get_method, write_reports
    from gvf.pipelines.collect import WorkerError

    methods = method or ["scripted"]
    try:
        for m in methods:
            get_method(m)
        custom = _custom_task(family, tool_spec, scene_seed, ", ".join(task))
        specs = [custom] if custom else [get_task(t) for t in task] if task else get_suite(suite)
        override = _goal_overrides(designated, goal)
        if override is not None and len(specs) != 1:
            raise ValueError("--designated/--goal apply to one task: add --task NAME")
        if seeds <= 0:
            raise ValueError(f"--seeds must be a positive number of runs per task, got {seeds}")
        setup = _setup(proposal, imitation, predictor, predictor_nodemo, samples, iterations, horizon, elites, replan_every,
                       proposal_share, oracle_samples, oracle_iterations, lerobot_policy, temperature, action_repeat, near_grasp,
                       to_budget, oracle_timestep, oracle_recheck, predictor_video, preset)
        check_setup(methods, setup)
        reports = []
        for m in methods:
            cache = out / "runs" / f"{m}.jsonl" if out is not None else None
            with Progress(TextColumn(f"eval [bold]{m}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(),
                          console=err, transient=as_json) as bar:
                job = bar.add_task("eval", total=len(specs))
                reports.append(evaluate_suite(specs, m, seeds, progress=lambda d, n: bar.update(job, completed=d),
                                              overrides=override, setup=setup, cache=cache, workers=workers,
                                              backend=backend, ray_address=ray_address))
            if cache is not None and override is None and not task and custom is None:  # a whole suite ran
                write_atomic(complete_marker(out, m), json.dumps(reports[-1]["splits"]).encode())
    except (*_user_errors(), WorkerError) as e:  # WorkerError: a --ray-address nothing answers at
        _fail(_message(e))
    if out is not None:
        write_reports(reports, out, setup, shlex.join(["gvf", *sys.argv[1:]]))
        err.print(f"wrote {out}/report.json, {out}/table.md and {out}/chart.png", highlight=False)
    if as_json:
        print(json.dumps(reports[0] if len(reports) == 1 else {"methods": reports}))
        return
    for report in reports:
        table = Table("task", "split", "family", "tool", "distance (cm)", "success", "tool grasped", title=report["method"])
        for r in report["tasks"]:
            table.add_row(r["task"], r["split"], r["family"], r["tool"] or "-", f"{r['mean_distance_cm']:.1f}",
                          f"{r['success_rate']:.0%}", f"{r['tool_grasped']:.0%}")
        Console().print(table)
        for split, agg in report["splits"].items():
            err.print(f"{report['method']} {split}: {agg['mean_distance_cm']:.2f} cm, {agg['success_rate']:.0%} success over "
                      f"{agg['tasks']} tasks", highlight=False)


@app.command("plan")
def plan_cmd(task: Optional[str] = typer.Option(None, help="Task name (gvf tasks lists them); or --family with --tool-spec."),
             family: Optional[str] = FAMILY, tool_spec: Optional[Path] = TOOL_SPEC_TASK, scene_seed: int = SCENE_SEED,
             method: str = typer.Option("gvf", help="gvf, vmpc, imitation, gvf-nodemo, gvf-video, oracle, oracle-vmpc, oracle-hand or scripted."),
             seed: int = typer.Option(0, help="Run index (as gvf eval's seeds)."),
             save: Optional[Path] = typer.Option(None, help="Write the Rerun recording (.rrd) here."),
             web: bool = WEB, web_port: int = WEB_PORT, grpc_port: int = GRPC_PORT, host: str = HOST,
             proposal: Optional[Path] = PROPOSAL, imitation: Optional[Path] = IMITATION, predictor: Optional[Path] = PREDICTOR,
             predictor_nodemo: Optional[Path] = PREDICTOR_NODEMO, predictor_video: Optional[Path] = PREDICTOR_VIDEO,
             lerobot_policy: Optional[Path] = LEROBOT_POLICY,
             samples: int = SAMPLES, iterations: int = ITERATIONS,
             horizon: int = HORIZON, elites: int = ELITES, replan_every: int = REPLAN_EVERY, proposal_share: Optional[float] = PROPOSAL_SHARE, temperature: Optional[float] = TEMPERATURE,
             action_repeat: Optional[int] = ACTION_REPEAT, near_grasp: Optional[int] = NEAR_GRASP, to_budget: bool = TO_BUDGET, preset: Optional[str] = PLANNER_PRESET,
             oracle_samples: Optional[int] = ORACLE_SAMPLES, oracle_iterations: Optional[int] = ORACLE_ITERATIONS,
             oracle_timestep: Optional[float] = ORACLE_TIMESTEP, oracle_recheck: int = ORACLE_RECHECK,
             as_json: bool = typer.Option(False, "--json")):
    """Run one task and log frames, goal, every CEM iteration's samples and costs, and the best predicted video to Rerun."""
    from gvf.pipelines.plan import plan_task

    sink = _sink(save, web, web_port, grpc_port, host)
    try:
        setup = _setup(proposal, imitation, predictor, predictor_nodemo, samples, iterations, horizon, elites, replan_every,
                       proposal_share, oracle_samples, oracle_iterations, lerobot_policy, temperature, action_repeat, near_grasp,
                       to_budget, oracle_timestep, oracle_recheck, predictor_video, preset)
        custom = _custom_task(family, tool_spec, scene_seed, task)
        if custom is None and task is None:
            raise ValueError("give --task NAME (gvf tasks lists them), or --family FAMILY --tool-spec FILE")
        result = plan_task(custom or task, method, setup, sink, seed)
        task = task or custom.name
    except _user_errors() as e:
        _fail(_message(e))
    if as_json:
        print(json.dumps(result))
    err.print(f"{task} with {method}: {result['mean_distance_cm']:.1f} cm, success {result['success']}, tool grasped "
              f"{result['tool_grasped']}" + (f"; wrote {save} (rerun {save})" if save else ""), highlight=False)


@eval_app.command("predictor")
def eval_predictor(checkpoint: Path = typer.Option(..., help="The --out of gvf train predictor (or its pretrained_model)."),
                   dataset: Path = typer.Option(..., help="Dataset to evaluate on (its held-out episodes if it was trained on)."),
                   episodes: int = typer.Option(20, help="At most this many episodes."),
                   proposal: Optional[Path] = typer.Option(None, help="Also measure ranking agreement with the sim oracle on "
                                                           "proposal samples (the --out of gvf train proposal)."),
                   suite: str = typer.Option("seen", help="Tasks for the ranking agreement: seen, novel, choice or all."),
                   samples: int = typer.Option(100, help="Proposal samples per task for the ranking agreement."),
                   ranking_after: str = typer.Option("12", help="Where the ranking's samples start: after N steps of the "
                                                     "scripted demonstrator (12: the tool in hand, near the pieces; 0: the "
                                                     "task's first frame), or 'grasp': right after the proposal's own first "
                                                     "sample that lifts a tool."),
                   horizon: int = typer.Option(21, help="Control steps each ranked sample spans (the planner's --horizon; a "
                                               "multiple of the predictor's action repeat)."),
                   curve: bool = typer.Option(False, help="Score every checkpoint of the run and draw the learning curve "
                                              "(PNG beside --out)."),
                   out: Optional[Path] = typer.Option(None, help="Also write the report as JSON to this file."),
                   as_json: bool = typer.Option(False, "--json")):
    """Tracking error of designated pixels, action sensitivity, ranking agreement with the oracle, PSNR/SSIM."""
    from gvf_data.dataset import write_atomic
    from gvf_data.tasks import suite as get_suite
    from gvf.pipelines.eval_predictor import evaluate_predictor, learning_curve

    try:
        get_suite(suite)
        if samples < 2:
            raise ValueError(f"--samples must be at least 2 (a ranking needs two), got {samples}")
        report = evaluate_predictor(checkpoint, dataset, episodes, proposal=proposal, suite_name=suite, samples=samples,
                                    ranking_after=ranking_after, horizon=horizon)
        report = {"command": shlex.join(["gvf", *sys.argv[1:]]), **report}  # what made the file, as every result records
        if curve:
            png = (out.with_suffix(".png") if out is not None else Path(checkpoint) / "learning_curve.png")
            report["learning_curve"] = learning_curve(checkpoint, dataset, png, proposal, suite, min(samples, 32), episodes,
                                                      ranking_after, horizon)
            report["learning_curve"]["png"] = str(png)
    except _user_errors() as e:
        _fail(_message(e))
    if out is not None:
        write_atomic(out, json.dumps(report, indent=2).encode())
    if as_json:
        print(json.dumps(report))
        return
    points = report.get("kind") == "points"
    if points:
        table = Table("step", "tracking error (px)", "leave in place (px)", "still points' drift (px)")
        for i, row in enumerate(report["per_step"]):
            table.add_row(str(i + 1), f"{row['tracking_px']:.2f}", f"{row['tracking_px_copy']:.2f}", f"{row['still_point_drift_px']:.2f}")
    else:
        table = Table("step", "PSNR model", "PSNR copy-last", "SSIM model", "SSIM copy-last", "tracking error (px)")
        for i, row in enumerate(report["per_step"]):
            table.add_row(str(i + 1), f"{row['psnr']:.2f}", f"{row['psnr_copy']:.2f}", f"{row['ssim']:.3f}", f"{row['ssim_copy']:.3f}",
                          f"{row['tracking_px']:.2f} (leave in place {row['tracking_px_copy']:.2f})")
    Console().print(table)
    err.print(f"{report['sequences']} sequences from {report['episodes']} episodes ({report['which']})", highlight=False)
    if report.get("action_sensitivity"):
        s = report["action_sensitivity"]
        err.print(("" if points else f"action sensitivity: last frame changes by {s['image']:.4f}, ") +
                  f"{'action sensitivity: ' if points else ''}tracked point by {s['point_px']:.2f} px when the actions are shuffled",
                  highlight=False)
    if "ranking" in report:
        r = report["ranking"]
        err.print(f"ranking agreement with the oracle: mean Spearman {r['mean_spearman']:.3f}, elite gain "
                  f"{r['mean_elite_gain']:.3f} over {len(r['tasks'])} tasks"
                  + (f" (left out, no sample lifted a tool: {', '.join(r['tasks_left_out'])})" if r["tasks_left_out"] else ""),
                  highlight=False)


class _TrainCommands(LazyGroup):
    """gvf train's commands, built when one is run (their options are the trainers' config fields)."""

    makers = {
        "proposal": ("The action proposal model g_theta (MDN over action sequences), on demonstrations.",
                     lambda: _train_proposal("proposal")),
        "imitation": ("The imitation baseline: g_theta also conditioned on the goal image.", lambda: _train_proposal("imitation")),
        "predictor": ("An action-conditioned predictor of the designated pixels: --kind points (policies/points.py) or video "
                      "(flows, masks, maps).", lambda: _train_predictor()),
    }


train_app = typer.Typer(cls=_TrainCommands, no_args_is_help=True,
                        help="Train a model: the action proposal or the imitation baseline (on demonstrations), or a predictor "
                             "(on any mix of data). Every option is a field of the trainer's config.")
app.add_typer(train_app, name="train")
AS_JSON = inspect.Parameter("as_json", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                            default=typer.Option(False, "--json", help="Print train_info as one JSON line."))


def _train(train: Callable, cfg, label: str, as_json: bool, done: Callable[[dict], str], **kwargs) -> None:
    """Run `train(cfg)` with a progress bar, then report: its train_info as JSON, or the line `done` makes of it."""
    from gvf.pipelines.training import is_main_process

    try:
        with Progress(TextColumn(f"train [bold]{cfg.out.name}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn(label + " {task.fields[loss]:.4f}"), TimeElapsedColumn(), TimeRemainingColumn(), console=err,
                      transient=as_json) as bar:
            job = bar.add_task("train", total=cfg.steps, loss=float("nan"))
            info = train(cfg, progress=lambda s, n, v: bar.update(job, completed=s, loss=v), **kwargs)
    except (*_user_errors(), FloatingPointError) as e:
        _fail(_message(e))
    if not is_main_process(cfg.device):  # under accelerate launch the first process reports
        return
    if as_json:
        print(json.dumps(info))
    else:
        err.print(done(info) + f" -> {cfg.out}/pretrained_model", highlight=False)


def _train_proposal(kind: str):
    """The command of `gvf train proposal` or `gvf train imitation`: TrainConfig's fields, a preset, --json."""
    from gvf.pipelines import train_proposal

    # not options: the command's own kind and record; the mixture's size and the held-out share, fixed for users (the
    # unimodal ablation and other splits are experiments: TrainConfig(components=1) in Python)
    opts = Options(train_proposal.TrainConfig, skip=("kind", "command", "components", "val_fraction"),
                   parse={"datasets": lambda v: tuple(map(Path, v))},
                   defaults={"average_from": "two thirds of --steps"})
    preset = inspect.Parameter("preset", inspect.Parameter.KEYWORD_ONLY, annotation=str, default=typer.Option(
        "recipe", help=f"Values for the fields not given: {' or '.join(train_proposal.PRESETS)} (the paper's model and windows)."))

    def body(preset: str, as_json: bool, **values):
        try:
            cfg = train_proposal.TrainConfig.preset(preset, kind=kind, **opts.given(values))
        except _user_errors() as e:
            _fail(_message(e))
        label = "loss" if cfg.grasp_weight else "nll"  # with the auxiliary loss the bar shows the sum
        _train(train_proposal.train, cfg, label, as_json, lambda i: f"held-out NLL {i['val_nll']:.3f} nats per action (train "
               f"{i['train_nll']:.3f}) on {i['val_episodes']} validation episodes")

    return command(body, opts, extra=[preset, AS_JSON])


def _train_predictor():
    """The command of `gvf train predictor`: the points trainer's fields and the video trainer's, picked by --kind."""
    from gvf.pipelines import train_points, train_predictor
    from gvf.pipelines.training import parse_dataset_arg
    from gvf.policies.factory import PREDICTOR_KINDS, predictor_kind

    pairs = {"datasets": lambda v: tuple(map(parse_dataset_arg, v))}
    configs = {"points": Options(train_points.PointsTrainConfig, skip=("command",), parse=pairs, label="--kind points"),
               "video": Options(train_predictor.PredictorTrainConfig, skip=("command",), label="--kind video",
                                parse={**pairs, "transforms": lambda v: tuple(t.strip() for x in v for t in x.split(","))})}
    trainers = {"points": train_points.train, "video": train_predictor.train}
    kind = inspect.Parameter("kind", inspect.Parameter.KEYWORD_ONLY, annotation=str, default=typer.Option(
        "points", help=f"{' or '.join(PREDICTOR_KINDS)}: where the designated pixels go (policies/points.py; it ranks and plans "
                       "better here) or the paper's video model. The other kind's own options are refused."))

    def body(kind: str, as_json: bool, **values):
        try:
            predictor_kind(kind)
            mine = configs[kind]
            own = {f.name for f in mine.fields()}
            for other in (opts for opts in configs.values() if opts is not mine):  # its own options, given with this kind
                wrong = [other.option(f.name) for f in other.fields() if f.name not in own and values.get(f.name) not in (None, [])]
                if wrong:
                    raise ValueError(f"{', '.join(wrong)}: option(s) of {other.label}, not of --kind {kind}")
            cfg = mine.config(**mine.given(values))
        except _user_errors() as e:
            _fail(_message(e))
        kwargs = {}
        if kind == "video":
            kwargs["announce"] = lambda sp: err.print(
                f"preset {cfg.preset}: {sp['mflop_per_frame']} MFLOP per predicted frame, {sp['ms_per_frame']} ms per frame at "
                f"batch {sp['samples']} ({sp['seconds_per_cem_iteration']} s per CEM iteration of {sp['samples']} x "
                f"{sp['horizon']} steps, {sp['gflops_per_s']} GFLOP/s)", highlight=False)

        def done(info):
            if kind == "video":
                return (f"held-out loss {info['val_loss']:.4f} (train {info['train_loss']:.4f}) on {info['val_episodes']} "
                        "validation episodes")
            v = info["validation"]
            return (f"held-out points after {info['horizon']} steps: {v['moving_px']:.2f} px off where they moved (leaving them "
                    f"in place: {v['moving_px_in_place']:.2f} px), {v['still_px']:.2f} px where they stayed")

        _train(trainers[kind], cfg, "loss", as_json, done, **kwargs)

    return command(body, *configs.values(), extra=[kind, AS_JSON])


pipeline_app = typer.Typer(help="The whole chain, from data collection to the results table.", no_args_is_help=True)
app.add_typer(pipeline_app, name="pipeline")


@pipeline_app.command("run")
def pipeline_run(preset: str = typer.Option("small", help="small (about 2 h on 2 CPU cores), paper or tiny."),
                 run: Path = typer.Option(Path("runs/small"), help="Directory of the run (data, models, eval)."),
                 until: Optional[str] = typer.Option(None, help="Stop after this stage.")):
    """Run every stage that is not complete yet (an interrupted run picks up where it stopped)."""
    from gvf.pipelines.pipeline import get_preset, gvf_executable, run_pipeline

    try:
        status = run_pipeline(get_preset(preset), run, gvf_executable(), lambda m: err.print(m, highlight=False, markup=False), until)
    except (*_user_errors(), RuntimeError) as e:
        _fail(_message(e))
    err.print(f"pipeline {preset}: " + ", ".join(f"{k} {v}" for k, v in status.items()), highlight=False)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":
    sys.exit(app())
