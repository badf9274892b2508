"""Dataset cards: rendered from the template in dataset_cards/ with huggingface_hub's DatasetCard."""

from __future__ import annotations

import platform
from collections import Counter
from importlib import metadata
from pathlib import Path

TEMPLATE = Path(__file__).resolve().parents[1] / "dataset_cards" / "gvf_dataset.md"
VERSIONED = ("gvf", "lerobot", "torch", "mujoco", "numpy", "datasets", "rerun-sdk")


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape a dataset or a checkpoint (recorded with each)."""
    out = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def render_card(repo_id: str, source: str, source_description: str, manifest: dict, infos: list[dict], frames: int) -> str:
    """The README.md of a dataset root: HF front matter (robotics, tags, license) and what made it."""
    from huggingface_hub import DatasetCard, DatasetCardData

    tools = Counter(name for info in infos for name in info.get("tools", []))
    grasped = sum(bool(i.get("grasped")) for i in infos)
    tool_grasped = sum(i.get("grasped_kind") == "tool" for i in infos)
    n = max(len(infos), 1)
    tasks = [i["task"] for i in infos if "task" in i]
    task_stats = {"task_episodes": len(tasks), "family_counts": sorted(Counter(t["family"] for t in tasks).items()),
                  "successes": sum(t["success"] for t in tasks), "attempts": sum(i.get("attempts", 1) for i in infos),
                  "mean_distance_cm": sum(t["mean_distance_cm"] for t in tasks) / max(len(tasks), 1)}
    card_data = DatasetCardData(
        license="apache-2.0", task_categories=["robotics"],
        tags=["LeRobot", "gvf", "simulation", "mujoco", "tool-use", f"source-{source}"],
        configs=[{"config_name": "default", "data_files": "data/*/*.parquet"}],
    )
    card = DatasetCard.from_template(
        card_data, template_path=str(TEMPLATE), source_description=source_description,
        episodes=len(infos), frames=frames, grasped=grasped, grasp_fraction=grasped / n, tool_grasped=tool_grasped,
        tool_grasp_fraction=tool_grasped / n, tool_counts=sorted(tools.items()), **task_stats, **{**manifest, "repo_id": repo_id, "source": source},
    )
    return str(card)
