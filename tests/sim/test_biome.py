from pathlib import Path

import pytest
import yaml

from vstrong.sim import BUILTIN_BIOMES, BiomeError, load_biome
from vstrong.sim.biome import parse_biome

DOCS = Path(__file__).resolve().parents[2] / "docs" / "biomes.md"


def test_builtins_load_with_expected_content():
    assert BUILTIN_BIOMES == (
        "forest-trail",
        "desert",
        "grass-hills",
        "forest-novel",
        "forest-hazards",
    )
    forest = load_biome("forest-trail")
    assert forest.trail.present and forest.driving.mode == "trail"
    assert {o.kind for o in forest.objects} >= {"tree", "bush"}
    desert = load_biome("desert")
    assert desert.driving.mode == "off_trail" and desert.trail.present
    assert {o.kind for o in desert.objects} >= {"rock", "cactus", "joshua_tree", "bush"}
    hills = load_biome("grass-hills")
    assert not hills.trail.present and hills.driving.mode == "off_trail"
    assert {o.kind for o in hills.objects} >= {"tree", "log"}
    assert hills.ground[0].class_name == "grass"
    novel = load_biome("forest-novel")
    # the forest-trail world plus object kinds the forest-trail biome never holds
    assert {o.kind for o in novel.objects} > {o.kind for o in forest.objects}
    hazards = load_biome("forest-hazards")
    # the forest trail plus boulders beside the wheels and on the driven line
    assert hazards.driving == forest.driving and hazards.trail == forest.trail
    rocks = [o for o in hazards.objects if o.kind == "rock"]
    assert "rock" not in {o.kind for o in forest.objects}
    assert any(o.close_side > 0 for o in rocks) and any(o.on_path > 0 for o in rocks)
    assert all(o.density == 0 and o.path_side == 0 for o in rocks)


def test_load_by_path(tmp_path):
    text = (Path(__file__).resolve().parents[2] / "src/vstrong/sim/biomes/desert.yaml").read_text()
    p = tmp_path / "my-desert.yaml"
    p.write_text(text.replace("name: desert", "name: my-desert"))
    spec = load_biome(p)
    assert spec.name == "my-desert" and spec.source == str(p)


def test_unknown_name_lists_builtins():
    with pytest.raises(BiomeError, match="forest-trail, desert, grass-hills"):
        load_biome("moon")


def test_missing_file_is_named(tmp_path):
    with pytest.raises(BiomeError, match="does not exist"):
        load_biome(tmp_path / "nope.yaml")


def _base() -> dict:
    return yaml.safe_load(
        (
            Path(__file__).resolve().parents[2] / "src/vstrong/sim/biomes/forest-trail.yaml"
        ).read_text()
    )


@pytest.mark.parametrize(
    ("mutate", "key", "what"),
    [
        (
            lambda d: d["terrain"]["relief"][0].update(amplitude="high"),
            "terrain.relief[0].amplitude",
            "number",
        ),
        (lambda d: d["objects"][0].update(kind="dragon"), "objects[0].kind", "one of"),
        (lambda d: d["objects"][1].update(height=[5, 2]), "objects[1].height", "min <= max"),
        (
            lambda d: d["ground"]["base"].update(colour=[1, 2, 3]),
            "ground.base.colour",
            "unknown key",
        ),
        (lambda d: d["ground"]["base"].update(**{"class": "bush"}), "ground.base.class", "one of"),
        (lambda d: d["objects"][0].pop("trunk"), "objects[0].trunk", "required"),
        (lambda d: d["trail"].update(width=2.5), "trail.width", "too narrow"),
        (
            lambda d: d["objects"][0]["material"].update(color=[300, 0, 0]),
            "objects[0].material.color",
            "0..255",
        ),
        (lambda d: d.pop("objects"), "objects", "required"),
        (lambda d: d["objects"][2].update(on_path=-1), "objects[2].on_path", ">= 0"),
        (lambda d: d["objects"][2].update(close_side="x"), "objects[2].close_side", "number"),
        (
            lambda d: d["driving"].update(mode="trail") or d["trail"].update(present=False),
            "driving.mode",
            "no trail",
        ),
    ],
)
def test_bad_values_name_file_and_key(tmp_path, mutate, key, what):
    doc = _base()
    mutate(doc)
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(BiomeError) as e:
        load_biome(p)
    assert str(p) in str(e.value) and key in str(e.value) and what in str(e.value)
    assert e.value.key == key


def test_invalid_yaml_names_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(BiomeError, match=r"broken\.yaml: not valid YAML"):
        load_biome(p)


def test_top_level_must_be_mapping():
    with pytest.raises(BiomeError, match="must be a mapping"):
        parse_biome(["a"], "inline")


def test_docs_fourth_biome_example_parses():
    """docs/biomes.md carries a complete fourth biome; it must stay loadable."""
    text = DOCS.read_text()
    start = text.index("```yaml\n# example: alpine-meadow")
    block = text[start + len("```yaml\n") : text.index("```", start + 7)]
    spec = parse_biome(yaml.safe_load(block), "docs/biomes.md")
    assert spec.name == "alpine-meadow"
    assert len(spec.objects) >= 2
