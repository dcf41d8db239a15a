"""Procedural off-road worlds (biomes), a z-buffer renderer and a simulated driver that
write complete driving logs: ``synthesize(SimConfig(biome="desert"), out)``."""

from vstrong.sim.biome import BUILTIN_BIOMES, BiomeError, BiomeSpec, load_biome
from vstrong.sim.classes import SIM_ONTOLOGY
from vstrong.sim.pipeline import SimConfig, Simulation, build_simulation, synthesize, write_log
from vstrong.sim.raster import numba_available, rasterise
from vstrong.sim.world import World, generate_world

__all__ = [
    "BUILTIN_BIOMES",
    "SIM_ONTOLOGY",
    "BiomeError",
    "BiomeSpec",
    "SimConfig",
    "Simulation",
    "World",
    "build_simulation",
    "generate_world",
    "load_biome",
    "numba_available",
    "rasterise",
    "synthesize",
    "write_log",
]
