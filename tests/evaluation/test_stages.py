"""A synthetic log's stage key covers its biome spec; object keys added to the spec later
leave the keys of biomes that do not use them as they were."""

from __future__ import annotations

from vstrong.evaluation.stages import log_stage
from vstrong.sim import SimConfig


def test_later_object_keys_are_keyed_only_where_a_biome_uses_them(tmp_path) -> None:
    trail = log_stage(tmp_path / "a", SimConfig(biome="forest-trail")).inputs["biome"]
    assert all("close_side" not in o and "on_path" not in o for o in trail["objects"])
    assert all("path_side" in o for o in trail["objects"])
    hazards = log_stage(tmp_path / "b", SimConfig(biome="forest-hazards")).inputs["biome"]
    rocks = [o for o in hazards["objects"] if o["kind"] == "rock"]
    assert {"close_side", "on_path"} == {
        k for o in rocks for k in ("close_side", "on_path") if k in o
    }
    # a different biome, a different log
    a = log_stage(tmp_path / "a", SimConfig(biome="forest-trail")).key
    assert a != log_stage(tmp_path / "a", SimConfig(biome="forest-hazards")).key
