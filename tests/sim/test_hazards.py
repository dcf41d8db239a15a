"""forest-hazards: boulders beside the wheels and on the driven line, which the driver
steers around; the drive stays clear of every obstacle, and other biomes are unchanged."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vstrong.logs import VehicleGeometry
from vstrong.sim.biome import load_biome
from vstrong.sim.classes import SIM_ONTOLOGY
from vstrong.sim.world import generate_world

ROCK = SIM_ONTOLOGY.id_of("rock")


def _gaps(world) -> np.ndarray:
    """(N,) free distance between the vehicle's side on the driven path and each object's
    footprint, metres."""
    o = world.objects
    d = np.linalg.norm(world.path[None, :, :] - o.centre[:, None, :2], axis=2).min(1)
    return d - o.footprint - 0.5 * VehicleGeometry().width


@pytest.fixture(scope="module")
def hazards():
    return generate_world(load_biome("forest-hazards"), seed=1, path_length=45.0)


@pytest.mark.slow
def test_hazard_boulders_lie_beside_the_wheels_and_on_the_trail(hazards) -> None:
    spec = hazards.spec
    clearance = spec.driving.clearance
    gaps = _gaps(hazards)
    rocks = hazards.objects.footprint_class == ROCK
    assert rocks.sum() >= 3
    # The drive is collision-free by construction, with the clearance to every obstacle.
    assert gaps.min() > clearance - 1e-6
    # The boulders come closer to the wheels than anything else the forest holds.
    assert np.median(gaps[rocks]) < np.median(gaps[~rocks])
    # One lies well inside the trail, and the driver leaves the trail to pass it.
    on_trail = np.abs(hazards.trail_offset(hazards.objects.centre[rocks, :2])) < 1.0
    assert on_trail.any()
    assert np.abs(hazards.trail_offset(hazards.path)).max() > 0.5 * spec.trail.width


@pytest.mark.slow
def test_without_the_new_placements_the_world_is_the_same() -> None:
    spec = load_biome("forest-hazards")
    rock_free = dataclasses.replace(
        spec, objects=tuple(o for o in spec.objects if o.kind != "rock")
    )
    trail = load_biome("forest-trail")
    a = generate_world(rock_free, seed=3, path_length=30.0)
    b = generate_world(dataclasses.replace(trail, name=spec.name), seed=3, path_length=30.0)
    np.testing.assert_array_equal(a.path, b.path)
    np.testing.assert_array_equal(a.objects.centre, b.objects.centre)
