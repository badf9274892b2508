"""One declaration per setting: `gvf train`'s options are its trainers' config fields (name, type, default and help
from the dataclass), walked here through the click commands typer builds."""

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import typer
import typer.testing

from conftest import refuse_here
from gvf.cli.main import app
from gvf.cli.options import Options, command, field_docs, shown
from gvf.pipelines.train_points import PointsTrainConfig
from gvf.pipelines.train_predictor import PredictorTrainConfig
from gvf.pipelines.train_proposal import TrainConfig

EXTRA = {"proposal": {"preset", "as_json"}, "imitation": {"preset", "as_json"}, "predictor": {"kind", "as_json"}}
"""Each command's own options: not a trainer's setting (which preset, which kind, how to report)."""


def _train_command(name: str):
    group = typer.main.get_command(app).get_command(None, "train")
    return group.get_command(None, name)


def _options(cmd) -> dict:
    return {p.name: p for p in cmd.params if p.param_type_name == "option"}


def test_every_train_option_is_one_field_of_its_trainers_config_with_its_default_and_doc():
    commands = {"proposal": [TrainConfig], "imitation": [TrainConfig], "predictor": [PointsTrainConfig, PredictorTrainConfig]}
    skipped = {"proposal": {"kind", "command", "components", "val_fraction"}, "imitation": {"kind", "command", "components", "val_fraction"},
               "predictor": {"command"}}
    for name, configs in commands.items():
        options = _options(_train_command(name))
        fields = {f.name: (f, cfg) for cfg in reversed(configs) for f in dataclasses.fields(cfg)}
        assert set(options) - EXTRA[name] == set(fields) - skipped[name], name  # each field an option, and no option of its own
        for option_name, option in options.items():
            if option_name in EXTRA[name]:
                continue
            field, cfg = fields[option_name]
            doc = field_docs(cfg)[option_name]
            assert option.help.startswith(doc), (name, option_name)  # the field's own doc line is the help
            assert option.default is None, "not given: the config's (or the preset's) value"
            if option_name == "average_from":  # derived from --steps: the help says how
                assert option.help.endswith("(default: two thirds of --steps)")
            elif field.default is not dataclasses.MISSING:
                said = ("on" if field.default else "off") if isinstance(field.default, bool) else shown(field.default)
                assert f"(default: {said}" in option.help, (name, option_name, option.help)
    assert len(_options(_train_command("proposal"))) + 1 <= 20, "gvf train proposal lists at most 20 options, --help included"


def test_a_derived_option_passes_only_what_was_given_and_the_configs_checks_refuse_the_rest(tmp_path):
    @dataclass(frozen=True)
    class Toy:
        """A config."""

        paths: tuple[Path, ...]
        """Inputs; repeatable."""
        rate: float = 0.5
        """How fast (in (0, 1])."""
        on: bool = True
        """A switch."""
        limit: int | None = None
        """An optional cap."""

        def __post_init__(self):
            if not 0 < self.rate <= 1:
                raise ValueError(f"--rate must be in (0, 1], got {self.rate}")

    opts = Options(Toy, parse={"paths": lambda v: tuple(map(Path, v))})
    seen = []

    def body(**values):
        seen.append(Toy(**opts.given(values)))

    toy = typer.Typer()
    toy.command("a")(command(body, opts))
    toy.command("b")(lambda: None)
    runner = typer.testing.CliRunner()
    assert runner.invoke(toy, ["a", "--path", "x", "--path", "y", "--no-on"]).exit_code == 0
    assert seen[-1] == Toy(paths=(Path("x"), Path("y")), rate=0.5, on=False, limit=None), "the rest is the dataclass's"
    assert runner.invoke(toy, ["a", "--path", "x", "--limit", "3", "--rate", "1"]).exit_code == 0
    assert (seen[-1].limit, seen[-1].rate, seen[-1].on) == (3, 1.0, True)
    helped = runner.invoke(toy, ["a", "--help"]).stdout
    assert "How fast (in (0, 1]). (default: 0.5)" in " ".join(helped.split()) and "--on" in helped and "--no-on" in helped
    failed = runner.invoke(toy, ["a", "--path", "x", "--rate", "2"])
    assert isinstance(failed.exception, ValueError) and "--rate must be in (0, 1], got 2.0" in str(failed.exception)
    assert runner.invoke(toy, ["a"]).exit_code == 2, "a required field is a required option"


def test_listing_a_command_never_imports_the_trainers():
    import subprocess
    import sys

    code = ("import sys; from typer.testing import CliRunner; from gvf.cli.main import app; "
            "CliRunner().invoke(app, ['objects']); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()[-1]
    assert out == "False", "gvf train's options are built only when gvf train runs"
    bad = refuse_here("train", "predictor", "--dataset", "x", "--out", "y", "--kind", "points", "--loss", "l1")
    assert bad.returncode == 2 and "--loss: option(s) of --kind video, not of --kind points" in bad.stderr
