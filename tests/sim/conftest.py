"""Small synthetic logs shared by the simulator tests (built once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.sim import SMALL
from vstrong.sim import BUILTIN_BIOMES, SimConfig, Simulation, build_simulation, write_log

# A small world (15 m view) with every kind of part (trunks, blobs, capped cones, rocks,
# cacti) and a photo texture, cheap to build for the kernel tests.
TINY_BIOME = """
name: tiny
view_distance: 15
terrain:
  relief:
    - {wavelength: 20, amplitude: 0.8}
ground:
  base: {class: grass, color: [62, 92, 38], color2: [118, 142, 62], texture: grass,
         texture_scale: 1.6, contrast: 1.2}
  layers:
    - {name: scree, class: gravel, color: [110, 108, 104], color2: [180, 176, 170],
       texture: gravel, coverage: 0.3, patch_size: 4}
trail:
  width: 4.0
  material: {class: trail, color: [105, 82, 58], color2: [160, 132, 98], texture: dirt,
             texture_scale: 1.5}
objects:
  - {kind: tree, density: 2, height: [5, 8], radius: [1.2, 2.0], path_side: 1.0,
     material: {color: [28, 62, 22], color2: [72, 110, 40], texture: leaves, contrast: 2},
     trunk: {color: [58, 42, 30], color2: [98, 78, 58], texture: bark, texture_scale: 0.8}}
  - {kind: conifer, density: 1, height: [5, 8], radius: [1.0, 1.8],
     material: {color: [18, 48, 24], color2: [46, 82, 40], texture: leaves},
     trunk: {color: [62, 44, 32], color2: [92, 70, 52], texture: bark}}
  - {kind: rock, density: 2, height: [0.4, 1.2], radius: [0.4, 1.0], path_side: 1.0,
     material: {color: [96, 80, 70], color2: [168, 146, 126], texture: rock, contrast: 1.3}}
  - {kind: cactus, density: 1, height: [1.5, 3], radius: [0.5, 1.0],
     material: {color: [58, 88, 50], color2: [98, 130, 80], texture: smooth}}
"""


@pytest.fixture(scope="session")
def tiny_sim(tmp_path_factory: pytest.TempPathFactory) -> Simulation:
    spec = tmp_path_factory.mktemp("tiny-biome") / "tiny.yaml"
    spec.write_text(TINY_BIOME)
    return build_simulation(SimConfig(biome=str(spec), frames=3, width=64, height=48, future_s=0.0))


@pytest.fixture(scope="session")
def biome_sims() -> dict[str, Simulation]:
    return {b: build_simulation(SimConfig(biome=b, seed=1, **SMALL)) for b in BUILTIN_BIOMES}


@pytest.fixture(scope="session")
def biome_logs(tmp_path_factory: pytest.TempPathFactory, biome_sims) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sim-logs")
    return {b: write_log(sim, root / b, progress=False) for b, sim in biome_sims.items()}
