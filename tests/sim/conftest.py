"""Small synthetic logs shared by the simulator tests (built once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.sim import SMALL
from vstrong.sim import BUILTIN_BIOMES, SimConfig, Simulation, build_simulation, write_log


@pytest.fixture(scope="session")
def biome_sims() -> dict[str, Simulation]:
    return {b: build_simulation(SimConfig(biome=b, seed=1, **SMALL)) for b in BUILTIN_BIOMES}


@pytest.fixture(scope="session")
def biome_logs(tmp_path_factory: pytest.TempPathFactory, biome_sims) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sim-logs")
    return {b: write_log(sim, root / b, progress=False) for b, sim in biome_sims.items()}
