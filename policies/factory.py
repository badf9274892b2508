"""One way to load any gvf model: a folder in, the model its config names out (as LeRobot's get_policy_class).

A model folder is a `pretrained_model/` (config.json + model.safetensors) or a training output directory
that holds one (`gvf train --out`); the config's registered type picks the class.
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path


PREDICTOR_FIELDS_BEFORE = {
    "push": False,  # before the contact prior: no push gate
    "kinematic_state": False,  # before the kinematic state prior: the state head predicted the whole change
    "workspace": None,  # before the workspace box: the commanded motion was unbounded
}


VIDEO_PREDICTOR = "gvf_predictor"  # the video prediction model (the paper's)
POINTS_PREDICTOR = "gvf_points"  # the points predictor (policies/points.py)
PREDICTOR = (VIDEO_PREDICTOR, POINTS_PREDICTOR)  # what a planner can rank with
PREDICTOR_KINDS = {"video": VIDEO_PREDICTOR, "points": POINTS_PREDICTOR}  # gvf train predictor --kind


def predictor_kind(name: str) -> str:
    """A --kind of predictor, checked against the registry."""
    if name not in PREDICTOR_KINDS:
        raise KeyError(f"unknown predictor kind {name!r}; valid kinds: {', '.join(PREDICTOR_KINDS)}")
    return name
PROPOSERS = ("gvf_proposal", "gvf_imitation")  # models that propose actions from frames (GVF's proposal, the imitation baseline)


class ModelError(ValueError):
    """A folder that holds no gvf model, or not the kind asked for."""


def model_classes() -> dict:
    """Registered config type -> model class, for every gvf model."""
    from gvf.policies.points import PointsModel
    from gvf.policies.predictor import VideoPredictor
    from gvf.policies.proposal import ImitationPolicy, ProposalPolicy

    return {"gvf_proposal": ProposalPolicy, "gvf_imitation": ImitationPolicy, VIDEO_PREDICTOR: VideoPredictor, POINTS_PREDICTOR: PointsModel}


def planning_predictor(model):
    """The planner's Predictor (policies/prediction.py) for a loaded predictor model: the video model behind
    LearnedPredictor, the points model behind PointsPredictor."""
    from gvf.policies.mpc import LearnedPredictor
    from gvf.policies.points import PointsModel, PointsPredictor

    return PointsPredictor(model) if isinstance(model, PointsModel) else LearnedPredictor(model)


def model_folder(path: Path) -> Path:
    """The pretrained_model folder of `path`: itself, its pretrained_model/ subfolder (gvf train's --out, a
    checkpoint), or checkpoints/last/pretrained_model/ (lerobot-train's --output_dir)."""
    path = Path(path)
    for candidate in (path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if candidate.is_dir():
            path = candidate
            break
    if not (path / "config.json").exists():
        raise ModelError(f"{path} holds no trained model (no config.json); give the --out of gvf train (or lerobot-train's "
                         "--output_dir) or its pretrained_model/")
    return path


def load_model(path: Path, expect: str | tuple[str, ...] | None = None, device: str | None = None):
    """The model in `path` (eval mode), on `device` (default cuda if available); `expect` names the allowed types."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig

    folder = model_folder(path)
    classes = model_classes()
    config = PreTrainedConfig.from_pretrained(folder)
    allowed = (expect,) if isinstance(expect, str) else (expect or tuple(classes))
    if config.type not in allowed:
        raise ModelError(f"{path} holds a {config.type!r} model; expected {' or '.join(allowed)}")
    if config.type == VIDEO_PREDICTOR:  # fields added since: a model saved before one existed was trained without it
        saved = json.loads((folder / "config.json").read_text())
        for name, before in PREDICTOR_FIELDS_BEFORE.items():
            if name not in saved:
                setattr(config, name, before)
    config.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints a progress line; stdout is for --json
        return classes[config.type].from_pretrained(folder, config=config).eval()
