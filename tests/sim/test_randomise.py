"""Domain randomisation: seeded, changes only the look, and varies what it says it does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vstrong.sim import SimConfig, build_simulation, load_biome
from vstrong.sim.classes import SIM_ONTOLOGY
from vstrong.sim.randomise import (
    OFF,
    CameraLook,
    Randomisation,
    camera_look,
    camera_response,
    frame_rng,
    randomise_biome,
)

# Enabled, every amount zero: a test switches on only what it checks.
NOTHING = Randomisation(
    enabled=True,
    **{
        f.name: 0.0
        for f in dataclasses.fields(Randomisation)
        if f.name not in ("enabled", "segment_frames", "puddle_cover")
    },
)
TINY = dict(biome="forest-trail", width=96, height=72, frames=4, frame_rate=2.0)


def _frame(cfg: SimConfig, i: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sim = build_simulation(cfg)
    r = sim.renderer.render(sim.frame_pose(i), frame_seed=i)
    look = camera_look(cfg.seed, cfg.randomisation)
    rgb = camera_response(r.rgb, look, frame_rng(cfg.seed, i), cfg.randomisation)
    return rgb, r.depth, r.label


def test_same_seed_same_look_other_seed_other_look():
    spec = load_biome("forest-trail")
    cfg = Randomisation(enabled=True)
    assert randomise_biome(spec, 3, cfg) == randomise_biome(spec, 3, cfg)
    looks = {randomise_biome(spec, s, cfg).ground[0].material.color for s in range(6)}
    assert len(looks) == 6
    assert randomise_biome(spec, 3, OFF) is spec
    assert camera_look(3, OFF) == CameraLook()


@pytest.mark.slow
def test_only_the_look_changes_geometry_and_labels_stay():
    on = _frame(SimConfig(**TINY, seed=2, randomisation=Randomisation(enabled=True)))
    off = _frame(SimConfig(**TINY, seed=2, randomisation=OFF))
    assert Randomisation() == OFF and not SimConfig().randomisation.enabled
    assert not np.array_equal(on[0], off[0])
    np.testing.assert_array_equal(on[1], off[1])
    np.testing.assert_array_equal(on[2], off[2])


def test_overcast_worlds_have_grey_skies_and_weak_sun():
    spec = load_biome("forest-trail")
    grey = randomise_biome(spec, 0, Randomisation(enabled=True, overcast=1.0))
    clear = randomise_biome(spec, 0, Randomisation(enabled=True, overcast=0.0))
    for s in (grey, clear):
        assert (
            s.view_distance == spec.view_distance and s.objects[0].height == spec.objects[0].height
        )
    r, g, b = grey.lighting.sky_horizon
    assert max(r, g, b) - min(r, g, b) <= 30  # grey-white, not blue
    assert grey.lighting.clouds >= 0.7
    assert grey.lighting.sun_intensity < spec.lighting.sun_intensity
    assert grey.lighting.shadow_strength < spec.lighting.shadow_strength


def test_bare_foliage_moves_crowns_towards_brown_grey():
    spec = load_biome("forest-trail")
    bare = randomise_biome(spec, 0, dataclasses.replace(NOTHING, bare_foliage=1.0))
    for before, after in zip(spec.objects, bare.objects, strict=True):
        if before.kind == "log":
            continue
        r0, g0, _ = before.material.color2
        r1, g1, _ = after.material.color2
        # Green crowns lose their green lead over red.
        assert (g1 - r1) < (g0 - r0)


@pytest.mark.slow
def test_puddles_mirror_the_sky_on_the_trail_only():
    dry = SimConfig(**TINY, seed=1, randomisation=OFF)
    wet_cfg = dataclasses.replace(NOTHING, puddles=1.0, puddle_cover=(0.6, 0.6))
    wet = SimConfig(**TINY, seed=1, randomisation=wet_cfg)
    assert build_simulation(wet).spec.trail.puddles == pytest.approx(0.6)
    a, _, label = _frame(dry)
    b, _, label_b = _frame(wet)
    np.testing.assert_array_equal(label, label_b)  # water is still the trail's class
    trail = label == SIM_ONTOLOGY.id_of("trail")
    changed = np.any(a != b, axis=2)
    assert changed[trail].mean() > 0.3
    assert not changed[~trail].any()
    # Water mirrors the (bright) sky: the trail gets brighter where it changed.
    assert b[changed].mean() > a[changed].mean()


@pytest.mark.slow
def test_zero_amounts_render_the_spec_as_written():
    off = _frame(SimConfig(**TINY, seed=2, randomisation=OFF))
    zero = _frame(SimConfig(**TINY, seed=2, randomisation=NOTHING))
    np.testing.assert_array_equal(off[0], zero[0])


def test_segments_get_their_own_look():
    spec = load_biome("forest-trail")
    cfg = Randomisation(enabled=True)
    a, b = randomise_biome(spec, 4, cfg, 0), randomise_biome(spec, 4, cfg, 1)
    assert a.ground[0].material != b.ground[0].material
    # The sun's direction is the world's: its shadows are baked into the ground.
    assert a.lighting.sun_azimuth == b.lighting.sun_azimuth
    assert camera_look(4, cfg, 0) != camera_look(4, cfg, 1)


def test_camera_response_is_seeded_and_varies():
    rgb = (np.random.default_rng(0).uniform(0, 255, (48, 64, 3))).astype(np.uint8)
    cfg = Randomisation(enabled=True)
    look = camera_look(5, cfg)
    one = camera_response(rgb, look, frame_rng(5, 0), cfg)
    np.testing.assert_array_equal(one, camera_response(rgb, look, frame_rng(5, 0), cfg))
    assert not np.array_equal(one, camera_response(rgb, look, frame_rng(5, 1), cfg))
    means = {
        round(float(camera_response(rgb, camera_look(s, cfg), frame_rng(s, 0), cfg).mean()))
        for s in range(6)
    }
    assert len(means) >= 4  # exposure / gamma differ between worlds
    assert camera_response(rgb, look, frame_rng(5, 0), OFF) is rgb


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("overcast", 1.5, "probability"),
        ("hue_deg", -1.0, ">= 0"),
        ("puddle_cover", (0.5, 0.2), "puddle_cover"),
    ],
)
def test_bad_randomisation_is_a_clear_error(field, value, match):
    rand = dataclasses.replace(Randomisation(enabled=True), **{field: value})
    cfg = SimConfig(randomisation=rand)
    with pytest.raises(ValueError, match=match):
        cfg.check()


@pytest.mark.parametrize(
    "field,value",
    [("overgrown", {"overgrown": 1.0}), ("two_track", {"two_track": 1.0})],
)
@pytest.mark.slow
def test_grassy_trails_change_the_trail_look_not_its_class(field, value):
    dry = SimConfig(**TINY, seed=1, randomisation=OFF)
    grassy = SimConfig(**TINY, seed=1, randomisation=dataclasses.replace(NOTHING, **value))
    assert getattr(build_simulation(grassy).spec.trail, field) > 0
    a, _, label = _frame(dry)
    b, _, label_b = _frame(grassy)
    np.testing.assert_array_equal(label, label_b)
    trail = label == SIM_ONTOLOGY.id_of("trail")
    changed = np.any(a != b, axis=2)
    assert changed[trail].mean() > 0.1
    assert not changed[~trail].any()
    # Grass is greener than the dirt trail.
    g = b[changed].astype(int)
    d = a[changed].astype(int)
    assert (g[:, 1] - g[:, 0]).mean() > (d[:, 1] - d[:, 0]).mean()


def test_trail_look_keys_in_a_spec():
    import yaml

    from vstrong.sim.biome import BUILTIN_BIOMES, parse_biome

    assert "forest-trail" in BUILTIN_BIOMES
    from importlib import resources

    doc = yaml.safe_load(
        resources.files("vstrong.sim").joinpath("biomes", "forest-trail.yaml").read_text()
    )
    doc["trail"].update(puddles=0.3, overgrown=0.2, two_track=0.4)
    t = parse_biome(doc, "test").trail
    assert (t.puddles, t.overgrown, t.two_track) == (0.3, 0.2, 0.4)
    doc["trail"]["puddles"] = 0.9
    with pytest.raises(ValueError, match=r"trail\.puddles"):
        parse_biome(doc, "test")
