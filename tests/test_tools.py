"""The object registry and user tool files."""

import json

import numpy as np
import pytest

from gvf_data import tools
from gvf_data.tools import SpecError, get_object, load_tool_spec, resolve_tools

RAKE_SPEC = {
    "name": "my_rake", "family": "custom", "mass": 0.15, "handle": 0,
    "parts": [
        {"type": "capsule", "size": [0.011, 0.09], "pos": [0.1, 0, 0.011], "euler": [0, 90, 0], "rgba": [0.8, 0.5, 0.2, 1]},
        {"type": "box", "size": [0.008, 0.08, 0.012], "pos": [0.0, 0, 0.012]},
    ],
}


def test_registry_has_the_sets_the_paper_needs():
    train, novel = tools.names("tool", "train"), tools.names("tool", "novel")
    assert len(train) >= 20 and len(novel) >= 10
    train_families = {get_object(n).family for n in train}
    novel_families = {get_object(n).family for n in novel}
    assert train_families >= {"t_rake", "l_hook", "stick", "spatula", "scraper", "brush"}
    assert not train_families & novel_families, "novel tools must have shapes not in the train families"
    assert {"bottle", "knife", "sponge", "fork", "y_shape"} <= novel_families and {"spoon", "ladle"} & novel_families
    assert len(tools.names("household")) >= 4 and len(tools.names("clutter")) >= 6
    for name in train + novel:
        tool = get_object(name)
        assert tool.handle is not None and tool.handle_width() <= tools.MAX_HANDLE_WIDTH


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(KeyError, match="t_rake_14"):
        get_object("hammerhead")
    with pytest.raises(KeyError) as e:
        resolve_tools("t_rake_14,nope")
    assert "nope" in e.value.args[0] and "train, novel" in e.value.args[0] and "bottle" in e.value.args[0]
    assert [t.name for t in resolve_tools("knife, bottle")] == ["knife", "bottle"]
    assert {t.split for t in resolve_tools("novel")} == {"novel"}


def test_part_geometry_closed_forms():
    box = tools.Part("box", (0.1, 0.02, 0.01), euler=(0, 0, 90))
    np.testing.assert_allclose(box.half_extent(), [0.02, 0.1, 0.01], atol=1e-12)  # a quarter turn swaps x and y
    lying = tools.Part("capsule", (0.01, 0.05), euler=(0, 90, 0))
    np.testing.assert_allclose(lying.half_extent(), [0.06, 0.01, 0.01], atol=1e-12)
    cyl = tools.Part("cylinder", (0.03, 0.07), euler=(0, 90, 0))
    np.testing.assert_allclose(cyl.half_extent(), [0.07, 0.03, 0.03], atol=1e-12)
    assert lying.volume() == pytest.approx(np.pi * 0.01**2 * 0.1 + 4 / 3 * np.pi * 0.01**3)
    rake = tools.tool_from_dict(RAKE_SPEC)
    assert rake.rest_height() == pytest.approx(0.0)  # both parts touch z = 0
    np.testing.assert_allclose(rake.handle_axis(), [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_tool_spec_file_round_trip(tmp_path, suffix):
    path = tmp_path / f"rake{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(RAKE_SPEC))
    else:
        import yaml
        path.write_text(yaml.safe_dump(RAKE_SPEC))
    tool = load_tool_spec(path)
    assert tool.name == "my_rake" and tool.split == "custom" and tool.kind == "tool" and len(tool.parts) == 2
    assert tool.parts[1].rgba == tools.Part("box", (1, 1, 1)).rgba  # default colour filled in
    assert tools.tool_from_dict(tools.tool_to_dict(tool)) == tool


@pytest.mark.parametrize("change, message", [
    ({"parts": []}, "non-empty list"),
    ({"mass": -1}, "mass must be between"),
    ({"handle": 5}, "handle must index one of the 2 parts"),
    ({"colour": "red"}, "unknown keys"),
    ({"name": "t_rake_14"}, "taken by a registered object"),
    ({"parts": [{"type": "cone", "size": [0.1]}]}, "valid types: box, capsule, cylinder, sphere"),
    ({"parts": [{"type": "box", "size": [0.1, 0.1]}]}, "needs size = 3 positive numbers"),
    ({"parts": [{"type": "box", "size": [0.3, 0.01, 0.01]}]}, "each side must be at most 40 cm"),
    ({"parts": [{"type": "box", "size": [0.05, 0.05, 0.01]}]}, "the gripper takes at most 7 cm"),
    ({"parts": [{"type": "box", "size": [0.05, 0.01, 0.01], "rgba": [2, 0, 0, 1]}]}, "rgba values must lie in"),
])
def test_malformed_tool_specs_say_what_is_wrong(tmp_path, change, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**RAKE_SPEC, **change}))
    with pytest.raises(SpecError, match=message) as e:
        load_tool_spec(path)
    assert str(path) in str(e.value)


def test_unparsable_and_missing_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(SpecError, match="not valid YAML"):
        load_tool_spec(bad)
    with pytest.raises(SpecError, match="cannot read tool spec"):
        load_tool_spec(tmp_path / "missing.json")
