"""The `gvf` command line (typer + rich): collect data, list objects, view episodes."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Optional

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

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


@app.command()
def collect(
    source: str = typer.Option(..., help="Data source: random, demo or proposal."),
    episodes: int = typer.Option(..., help="Episodes the dataset holds at the end (a rerun resumes)."),
    root: Path = typer.Option(..., help="Dataset directory."),
    seed: int = typer.Option(0, help="Episode i depends only on (seed, i)."),
    objects: str = typer.Option("tools", help="Object set: tools, household or mixed."),
    tools: Optional[str] = typer.Option(None, help="Tool pool: train, novel, all, custom or NAME[,NAME...] (default train, or custom with --tool-spec)."),
    tool_spec: list[Path] = typer.Option([], help="A tool of your own (JSON/YAML, see README); repeatable."),
    steps: int = typer.Option(30, help="Frames per episode."),
    height: int = typer.Option(48, help="Image height."),
    width: int = typer.Option(64, help="Image width."),
    video: bool = typer.Option(False, "--video/--images", help="Store frames as MP4 (lossy) or PNG images (exact)."),
    keep_failures: bool = typer.Option(False, help="demo: keep failed demonstrations (marked) instead of retrying."),
    policy: Optional[Path] = typer.Option(None, help="proposal: the trained model (gvf train proposal --out DIR)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
):
    """Collect episodes into a crash-safe LeRobot dataset."""
    from pipelines.collect import Collection, CollectConfig

    try:
        pool = tools if tools is not None else ("custom" if tool_spec else "train")
        cfg = CollectConfig(source=source, episodes=episodes, root=root, seed=seed, objects=objects, tools=pool,
                            tool_specs=tuple(tool_spec), steps=steps, height=height, width=width, use_videos=video,
                            keep_failures=keep_failures, policy=policy)
        collection = Collection(cfg)
    except _user_errors() as e:
        _fail(_message(e))
    with Progress(TextColumn("collect [bold]{task.fields[source]}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=as_json) as bar:
        task = bar.add_task("collect", total=episodes, source=source, completed=len(collection.journal.committed()))
        summary = collection.run(progress=lambda done, total: bar.update(task, completed=done))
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
    web: bool = typer.Option(False, help="Serve Rerun's web viewer locally."),
    web_port: int = typer.Option(9090, help="Port of the web viewer."),
):
    """Log one episode to Rerun: camera, state, action, gripper, object positions, grasp events."""
    from pipelines.view import log_episode

    if save is None and not web:
        _fail("give --save FILE.rrd to write a recording, or --web to serve the viewer")
    try:
        out = log_episode(root, episode, save=save, web=web, web_port=web_port)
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
    """List the tasks of a suite (name, split, family, tool)."""
    if ctx.invoked_subcommand is not None:
        return
    from gvf_data.tasks import suite as get_suite

    try:
        specs = get_suite(suite)
    except _user_errors() as e:
        _fail(_message(e))
    if as_json:
        print(json.dumps([{"name": t.name, "split": t.split, "family": t.family, "tool": t.tool, "seed": t.seed,
                           "steps": t.steps} for t in specs]))
        return
    table = Table("name", "split", "family", "tool", "steps")
    for t in specs:
        table.add_row(t.name, t.split, "push (one object)" if t.drop_last else t.family, t.tool or "-", str(t.steps))
    Console().print(table)


@tasks_app.command("show")
def tasks_show(name: str = typer.Argument(..., help="Task name (gvf tasks lists them)."),
               save: Path = typer.Option(..., help="PNG file to write."),
               scale: int = typer.Option(8, help="Upscaling of the 48x64 camera image."),
               designated: list[str] = typer.Option([], help=DESIGNATED_HELP),
               goal: list[str] = typer.Option([], help=GOAL_HELP)):
    """Render a task's first frame with its designated points and goal arrows."""
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import get_task
    from pipelines.task_view import save_task_image

    try:
        task = get_task(name).instance()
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


@app.command("eval")
def eval_cmd(method: str = typer.Option("scripted", help="Method: scripted (more with the planner issue)."),
             suite: str = typer.Option("all", help="seen, novel, choice or all."),
             task: list[str] = typer.Option([], help="Run only these tasks (repeatable)."),
             seeds: int = typer.Option(1, help="Runs per task."),
             designated: list[str] = typer.Option([], help=DESIGNATED_HELP),
             goal: list[str] = typer.Option([], help=GOAL_HELP),
             out: Optional[Path] = typer.Option(None, help="Also write the report as JSON to this file."),
             as_json: bool = typer.Option(False, "--json", help="Print the report as JSON.")):
    """Run a method on the task suite: per-task distance to goal (cm), mean and success rate."""
    from gvf_data.tasks import get_task, suite as get_suite
    from pipelines.evaluate import evaluate_suite, get_method

    try:
        get_method(method)
        specs = [get_task(t) for t in task] if task else get_suite(suite)
        override = _goal_overrides(designated, goal)
        if override is not None and len(specs) != 1:
            raise ValueError("--designated/--goal apply to one task: add --task NAME")
        if seeds <= 0:
            raise ValueError(f"--seeds must be a positive number of runs per task, got {seeds}")
        with Progress(TextColumn(f"eval [bold]{method}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=err, transient=as_json) as bar:
            job = bar.add_task("eval", total=len(specs))
            report = evaluate_suite(specs, method, seeds, progress=lambda d, n: bar.update(job, completed=d), overrides=override)
    except _user_errors() as e:
        _fail(_message(e))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2))
    if as_json:
        print(json.dumps({k: v for k, v in report.items()}))
        return
    table = Table("task", "split", "family", "tool", "distance (cm)", "success", "tool grasped")
    for r in report["tasks"]:
        table.add_row(r["task"], r["split"], r["family"], r["tool"] or "-", f"{r['mean_distance_cm']:.1f}",
                      f"{r['success_rate']:.0%}", f"{r['tool_grasped']:.0%}")
    Console().print(table)
    for split, agg in report["splits"].items():
        err.print(f"{split}: {agg['mean_distance_cm']:.2f} cm, {agg['success_rate']:.0%} success over {agg['tasks']} tasks", highlight=False)


TRAINABLE = {"proposal": "the action proposal model g_theta (MDN over action sequences)",
             "imitation": "the imitation baseline: g_theta also conditioned on the goal image"}


@app.command("train")
def train_cmd(model: str = typer.Argument(..., help="What to train: proposal or imitation."),
              dataset: list[Path] = typer.Option(..., help="Demonstration dataset (gvf collect --source demo); repeatable."),
              out: Path = typer.Option(..., help="Output directory."),
              steps: int = typer.Option(1500), batch_size: int = typer.Option(32), seed: int = typer.Option(0),
              device: str = typer.Option("auto", help="auto (cuda if available), cpu or cuda."),
              components: int = typer.Option(10, help="Mixture components (1: the unimodal ablation)."),
              resume: bool = typer.Option(False, help="Continue from the last checkpoint in --out."),
              init_from: Optional[Path] = typer.Option(None, help="Local VGG-16 state dict for the first conv layer."),
              save_every: int = typer.Option(500, help="Checkpoint period (steps)."),
              as_json: bool = typer.Option(False, "--json")):
    """Train a model on demonstrations (maximum likelihood on 10-step windows): proposal or imitation."""
    from pipelines.train_proposal import TrainConfig, train

    try:
        if model not in TRAINABLE:
            raise KeyError(f"unknown model {model!r}; valid: {', '.join(TRAINABLE)}")
        if init_from is not None and not init_from.exists():
            raise ValueError(f"--init-from {init_from} does not exist")
        cfg = TrainConfig(datasets=tuple(dataset), out=out, kind=model, steps=steps, batch_size=batch_size, seed=seed,
                          device=device, num_components=components, resume=resume, init_from=init_from, save_every=save_every)
        with Progress(TextColumn(f"train [bold]{model}"), BarColumn(), MofNCompleteColumn(), TextColumn("nll {task.fields[loss]:.3f}"),
                      TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=as_json) as bar:
            job = bar.add_task("train", total=steps, loss=float("nan"))
            info = train(cfg, progress=lambda s, n, loss: bar.update(job, completed=s, loss=loss))
    except _user_errors() as e:
        _fail(_message(e))
    if as_json:
        print(json.dumps(info))
    else:
        err.print(f"held-out NLL {info['val_nll']:.3f} nats per action (train {info['train_nll']:.3f}) on "
                  f"{info['val_episodes']} validation episodes -> {out}/pretrained_model", highlight=False)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":
    sys.exit(app())
