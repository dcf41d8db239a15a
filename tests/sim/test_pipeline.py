import copy
import hashlib
from pathlib import Path

import numpy as np
import pytest

from tests.support.sim import SMALL, wheel_points_on_traversable
from vstrong.geometry import wheel_contact_points
from vstrong.logs import Log, validate
from vstrong.sim import BUILTIN_BIOMES, SimConfig, numba_available, synthesize
from vstrong.sim.classes import EGO, SKY


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.mark.parametrize("biome", BUILTIN_BIOMES)
@pytest.mark.slow
def test_logs_validate(biome_logs, biome):
    report = validate(biome_logs[biome], deep=True)
    assert report.ok, report.error
    assert report.warnings == []
    s = report.summary
    assert s["frames"] == SMALL["frames"] and s["labels"] and s["ego_mask"] and s["bev_map"]
    assert s["pose_rate_hz"] == 50.0 and s["frame_rate_hz"] == 2.0
    assert (biome_logs[biome] / "preview.png").is_file()


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_world(tmp_path):
    cfg = dict(
        biome="desert",
        seed=1,
        width=96,
        height=72,
        frames=4,
        preview_frames=2,
        depth_noise_px=0.1,
        depth_dropout=0.05,
    )
    first = synthesize(SimConfig(**cfg), tmp_path / "first", progress=False)
    again = synthesize(SimConfig(**cfg, workers=1), tmp_path / "again", progress=False)
    digest = _digest(first)
    assert (
        len(digest) == 4 * 3 + 6
    )  # frames x (image, depth, label) + tables, yaml, mask, bev, preview
    assert _digest(again) == digest
    other = synthesize(SimConfig(**{**cfg, "seed": 2}), tmp_path / "other", progress=False)
    a, b = Log.open(first), Log.open(other)
    assert not np.array_equal(a.load_image(0), b.load_image(0))
    assert not np.allclose(a.poses[:100, :3, 3], b.poses[:100, :3, 3])
    assert not np.array_equal(a.bev_map.lethal, b.bev_map.lethal)


@pytest.mark.parametrize("biome", BUILTIN_BIOMES)
@pytest.mark.slow
def test_labels_agree_with_depth(biome_logs, biome):
    log = Log.open(biome_logs[biome])
    ego = log.ego_mask
    assert ego.any() and ego[-1].mean() > 0.5 and not ego[0].any()  # hood at the bottom
    for frame in log:
        sky = frame.label == SKY
        assert np.isnan(frame.depth[sky]).all()
        assert np.isfinite(frame.depth[~sky]).all()  # every surface pixel has depth
        np.testing.assert_array_equal(frame.label == EGO, ego)
        assert sky.any()


@pytest.mark.parametrize("biome", BUILTIN_BIOMES)
@pytest.mark.slow
def test_frames_mix_traversable_ground_and_obstacles(biome_logs, biome):
    log = Log.open(biome_logs[biome])
    mixed = 0
    for i in range(len(log)):
        trav = log.meta.ontology.traversability(log.load_label(i))
        mixed += int((trav == 1).mean() > 0.2 and (trav == 0).mean() > 0.005)
    assert mixed >= 0.9 * len(log)


@pytest.mark.parametrize("biome", BUILTIN_BIOMES)
@pytest.mark.slow
def test_future_wheel_points_land_on_traversable_pixels(biome_logs, biome):
    on, n = wheel_points_on_traversable(Log.open(biome_logs[biome]))
    assert n > 1000
    assert on / n >= 0.97, f"{biome}: {on}/{n} = {on / n:.4f}"


@pytest.mark.parametrize("biome", BUILTIN_BIOMES)
@pytest.mark.slow
def test_bev_marks_objects_and_path_avoids_them(biome_logs, biome_sims, biome):
    log = Log.open(biome_logs[biome])
    bev = log.bev_map
    sim = biome_sims[biome]
    assert np.array_equal(bev.lethal, sim.world.bev.lethal)
    obj = sim.world.objects
    rc, inside = bev.grid.world_to_cell(obj.centre[:, :2])
    assert bev.lethal[rc[inside, 0], rc[inside, 1]].all()  # every object's cell
    # Every object-surface point below vehicle height lies on a lethal cell.
    low = obj.tris[(obj.tris[..., 2] < obj.centre[obj.tri_object][:, None, 2] + 2.5).all(1)]
    pts = low.mean(1)[:, :2]
    rc, inside = bev.grid.world_to_cell(pts)
    assert bev.lethal[rc[inside, 0], rc[inside, 1]].mean() == 1.0
    # The wheels and the vehicle centre line never touch a lethal cell.
    left, right = wheel_contact_points(log.poses, log.meta.vehicle.track_width)
    for p in (left, right, log.poses[:, :3, 3]):
        rc, inside = bev.grid.world_to_cell(p[:, :2])
        assert inside.all()
        assert not bev.lethal[rc[:, 0], rc[:, 1]].any()
    # Lethal cells are exactly the obstacle classes.
    lethal_ids = [c.id for c in log.meta.ontology.classes if c.lethal]
    np.testing.assert_array_equal(bev.lethal, np.isin(bev.classes, lethal_ids))


@pytest.mark.skipif(not numba_available(), reason="numba missing")
@pytest.mark.slow
def test_numba_and_numpy_render_identical_frames(biome_sims):
    sim = biome_sims["forest-trail"]
    renderer = copy.copy(sim.renderer)
    for i in (0, 7):
        renderer.backend = "numba"
        a = renderer.render(sim.frame_pose(i), frame_seed=i)
        renderer.backend = "numpy"
        b = renderer.render(sim.frame_pose(i), frame_seed=i)
        assert a.rgb.tobytes() == b.rgb.tobytes()
        assert a.depth.tobytes() == b.depth.tobytes()
        assert a.label.tobytes() == b.label.tobytes()


@pytest.mark.slow
def test_depth_noise_and_dropouts(tmp_path):
    cfg = dict(biome="grass-hills", seed=3, width=96, height=72, frames=2, preview_frames=0)
    clean = Log.open(synthesize(SimConfig(**cfg), tmp_path / "clean", progress=False))
    noisy = Log.open(
        synthesize(
            SimConfig(**cfg, depth_noise_px=0.05, depth_dropout=0.1),
            tmp_path / "noisy",
            progress=False,
        )
    )
    d0, d1 = clean.load_depth(1), noisy.load_depth(1)
    both = np.isfinite(d0) & np.isfinite(d1)
    assert 0.03 < 1 - np.isfinite(d1[np.isfinite(d0)]).mean() < 0.3
    err = np.abs(d1[both] - d0[both])
    far, near = d0[both] > 20, d0[both] < 5
    assert err[far].mean() > 5 * err[near].mean()  # stereo noise grows with depth
    np.testing.assert_array_equal(clean.load_image(1), noisy.load_image(1))
    assert not (tmp_path / "clean" / "preview.png").exists()


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("frames", 0, "frames must be positive"),
        ("width", 4, "image size"),
        ("pose_rate", 5.0, "pose_rate"),
        ("speed", 0.0, "speed"),
        ("depth_dropout", 1.5, "depth_dropout"),
        ("backend", "cuda", "backend"),
    ],
)
def test_bad_config_is_a_clear_error(tmp_path, field, value, match):
    from vstrong.utils.errors import UserError

    with pytest.raises(ValueError, match=match) as e:
        synthesize(SimConfig(**{field: value}), tmp_path / "x", progress=False)
    assert isinstance(e.value, UserError)  # printed by the CLI as one line
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_existing_output_needs_overwrite(biome_logs):
    from vstrong.utils.errors import UserError

    with pytest.raises(FileExistsError, match="--overwrite") as e:
        synthesize(SimConfig(biome="desert", seed=1, **SMALL), biome_logs["desert"], progress=False)
    assert isinstance(e.value, UserError)


@pytest.mark.slow
def test_640x480_works(tmp_path):
    log = Log.open(
        synthesize(
            SimConfig(biome="desert", width=640, height=480, frames=1, preview_frames=1),
            tmp_path / "big",
            progress=False,
        )
    )
    assert log.meta.camera.size == (640, 480)
    assert log.load_image(0).shape == (480, 640, 3)


@pytest.mark.slow
def test_a_long_trail_drive_whose_smoothed_path_falls_short_takes_a_longer_stretch() -> None:
    # forest-trail seed 200 at 3 m/s for 181 s: smoothing the first 580 m of its winding
    # guide gave a 579 m path, which used to fail the world; a longer stretch of the
    # guide is taken only in such a case.
    from vstrong.sim.drive import arc_length
    from vstrong.sim.pipeline import build_simulation

    sim = build_simulation(SimConfig(biome="forest-trail", frames=1811, seed=200, frame_rate=10.0))
    assert arc_length(sim.world.path)[-1] >= 3.0 * 181
