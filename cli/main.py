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
    source: str = typer.Option(..., help="Data source: random."),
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
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
):
    """Collect episodes into a crash-safe LeRobot dataset."""
    from pipelines.collect import Collection, CollectConfig

    try:
        pool = tools if tools is not None else ("custom" if tool_spec else "train")
        cfg = CollectConfig(source=source, episodes=episodes, root=root, seed=seed, objects=objects, tools=pool,
                            tool_specs=tuple(tool_spec), steps=steps, height=height, width=width, use_videos=video)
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


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":
    sys.exit(app())
