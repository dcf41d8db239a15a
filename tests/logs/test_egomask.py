"""Ego masks: polygon rasterisation, the static pixels of a drive, rewriting a log."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vstrong.cli.main import main
from vstrong.geometry import CameraIntrinsics, make_se3
from vstrong.logs import Log, LogWriter, Rig
from vstrong.logs.egomask import (
    EgoMaskError,
    apply_ego_masks,
    log_mask,
    rasterize_naive,
    rasterize_polygons,
    read_polygon_file,
    static_pixel_mask,
)
from vstrong.logs.format import LogMeta, rig_camera
from vstrong.logs.log import read_meta

EGO_MASKS = Path(__file__).resolve().parents[2] / "data" / "ego_masks"
R_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def test_rectangle_and_triangle_hand_computed() -> None:
    # Vertices between pixel centres: columns 1..3, rows 1..2.
    rect = np.array([[0.5, 0.5], [3.5, 0.5], [3.5, 2.5], [0.5, 2.5]])
    want = np.zeros((4, 5), bool)
    want[1:3, 1:4] = True
    np.testing.assert_array_equal(rasterize_polygons([rect], (5, 4)), want)
    # Edges through pixel centres: the left and top edges are inside, the hypotenuse
    # (a right edge) outside: the centres with c, r >= 0 and c + r < 4, 4+3+2+1 of them.
    tri = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    c, r = np.meshgrid(np.arange(5), np.arange(5))
    np.testing.assert_array_equal(rasterize_polygons([tri], (5, 5)), c + r < 4)
    assert rasterize_polygons([tri], (5, 5)).sum() == 10
    # A square drawn to the image's far edges covers the whole image.
    full = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [0.0, 4.0]])
    assert rasterize_polygons([full], (5, 4)).all()
    # Two squares sharing an edge tile it: every pixel once, the union has no gap.
    left = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 4.0], [0.0, 4.0]])
    right = np.array([[2.0, 0.0], [5.0, 0.0], [5.0, 4.0], [2.0, 4.0]])
    a, b = rasterize_polygons([left], (5, 4)), rasterize_polygons([right], (5, 4))
    assert not (a & b).any() and (a | b).all() and a[:, :2].all() and not a[:, 2:].any()


def test_vectorised_rasterisation_matches_the_naive_loop() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        # Random (also self-intersecting, partly outside) polygons, some on integer vertices.
        polys = [rng.uniform(-5, 35, (rng.integers(3, 9), 2)) for _ in range(2)]
        polys.append(np.round(rng.uniform(0, 30, (5, 2))))
        np.testing.assert_array_equal(
            rasterize_polygons(polys, (30, 20)), rasterize_naive(polys, (30, 20))
        )


def _moving_drive(n: int = 12) -> tuple[list[np.ndarray], np.ndarray]:
    """Frames of a scene sliding past a still body (the bottom rows and a block at the
    left edge); the body's mask."""
    rng = np.random.default_rng(1)
    # Texture of about 10 px (a blur of pixel noise would leave too little to see).
    coarse = rng.integers(0, 256, (6, 40, 3), dtype=np.uint8)
    world = cv2.resize(coarse, (400, 60), interpolation=cv2.INTER_CUBIC)
    body = np.zeros((60, 80), bool)
    body[48:] = True
    body[10:30, :12] = True
    body_rgb = np.array([90, 90, 100], np.uint8)
    frames = []
    for k in range(n):
        f = world[:, 20 * k : 20 * k + 80].copy()
        f[body] = body_rgb
        frames.append(f)
    return frames, body


def test_static_pixels_of_a_drive_are_the_body() -> None:
    frames, body = _moving_drive()
    m = static_pixel_mask(frames)
    # The closing / opening may move the outline by a pixel or two, no more.
    assert (m & body).sum() / body.sum() > 0.97
    assert (m & ~body).sum() < 0.02 * body.sum()
    # A robot standing still: nothing changes, so nothing can be told apart.
    with pytest.raises(ValueError, match="stood still"):
        static_pixel_mask([frames[0]] * 5)
    with pytest.raises(ValueError, match="at least 3"):
        static_pixel_mask(frames[:2])


def _write_log(out: Path, rig: bool) -> Path:
    cam = CameraIntrinsics(20, 10, 10.0, 10.0, 10.0, 5.0)
    T = make_se3(R_OPTICAL, [0.0, 0.0, 1.0])
    cams = (rig_camera("front", cam, T), rig_camera("rear", cam.scaled(10, 5), T)) if rig else ()
    meta = LogMeta(
        camera=cam, T_vehicle_camera=T, cameras=cams, camera_name="front" if rig else "camera"
    )
    frames, _ = _moving_drive(4)
    with LogWriter(out, meta) as w:
        for k in range(4):
            for c in meta.camera_names:
                size = meta.rig_camera(c).camera.size
                # Rows 44.. of the drive: the body's bottom strip from row 48 on.
                rgb = np.ascontiguousarray(frames[k][44 : 44 + size[1], : size[0]])
                w.add_frame(0.1 * k, rgb, np.full(size[::-1], np.nan), camera=c if rig else None)
        w.set_poses([0.0, 0.5], np.stack([np.eye(4)] * 2))
    return out


def test_apply_to_a_one_camera_log_and_a_rig(tmp_path: Path) -> None:
    one = _write_log(tmp_path / "one", rig=False)
    m = np.zeros((10, 20), bool)
    m[7:] = True
    apply_ego_masks(one, {"camera": m})
    np.testing.assert_array_equal(Log.open(one).ego_mask, m)
    assert read_meta(one).ego_mask == "ego_mask.png"
    rig = _write_log(tmp_path / "rig", rig=True)
    before = (rig / "cameras" / "front" / "images" / "000000.png").read_bytes()
    apply_ego_masks(rig, {"rear": np.ones((5, 10), bool)})
    r = Rig.open(rig)
    assert r["rear"].ego_mask.all() and r["front"].meta.ego_mask is None
    assert (rig / "cameras" / "front" / "images" / "000000.png").read_bytes() == before
    # A wrong size or camera changes nothing.
    with pytest.raises(EgoMaskError, match="no camera 'side'"):
        apply_ego_masks(rig, {"side": m})
    with pytest.raises(EgoMaskError, match="mask is"):
        apply_ego_masks(rig, {"front": np.ones((3, 3), bool)})
    assert Rig.open(rig)["front"].meta.ego_mask is None
    assert not list(tmp_path.glob(".rig.tmp-*"))


def test_polygon_file_source_and_log_coordinates(tmp_path: Path) -> None:
    log = _write_log(tmp_path / "rig", rig=True)
    meta = read_meta(log)
    doc = {
        "coordinates": "source",
        "cameras": {"rear": {"size": [20, 10], "polygons": [[[0, 6], [20, 6], [20, 10], [0, 10]]]}},
    }
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(doc))
    # Drawn on 20x10 source images, the log's rear camera is 10x5: resized with it.
    m = log_mask(read_polygon_file(tmp_path / "p.yaml"), "rear", meta)
    assert m.shape == (5, 10) and m[3:].all() and not m[:3].any()
    # A drawing of another shape than the log's images would be stretched onto them.
    doc["cameras"]["rear"]["size"] = [10, 10]
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(EgoMaskError, match="drawn on 10x10, not the shape of the log's 10x5"):
        log_mask(read_polygon_file(tmp_path / "p.yaml"), "rear", meta)
    doc["cameras"]["rear"]["size"] = [20, 10]
    doc["coordinates"] = "log"
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(EgoMaskError, match="drawn on 20x10"):
        log_mask(read_polygon_file(tmp_path / "p.yaml"), "rear", meta)
    for bad, msg in (
        ({"cameras": {"a": {"size": [4, 4], "polygons": [[[0, 0], [1, 1]]]}}}, "3 or more"),
        ({"cameras": {"a": {"polygons": []}}}, "size"),
        ({"coordinates": "world", "cameras": {}}, "source or log"),
        ([1, 2], "cameras: mapping"),
    ):
        (tmp_path / "bad.yaml").write_text(yaml.safe_dump(bad))
        with pytest.raises(EgoMaskError, match=msg):
            read_polygon_file(tmp_path / "bad.yaml")


def test_cli_ego_mask_from_polygons_and_from_the_drive(tmp_path: Path, capsys) -> None:
    log = _write_log(tmp_path / "rig", rig=True)
    doc = {
        "cameras": {"front": {"size": [20, 10], "polygons": [[[0, 8], [20, 8], [20, 10], [0, 10]]]}}
    }
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(doc))
    rc = main(["logs", "ego-mask", str(log), "--polygons", str(tmp_path / "p.yaml"),
               "--overlays", str(tmp_path / "ov")])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "front        ego mask  20.0% of the image" in out
    assert Rig.open(log)["front"].ego_mask[8:].all()
    assert (tmp_path / "ov" / "front.png").is_file() and (tmp_path / "ov" / "rear.png").is_file()
    # The drive of the test log slides 20 px a frame past a still body: its bottom 6 rows.
    assert (
        main(["logs", "ego-mask", str(log), "--from-drive", "--cameras", "front", "--dry-run"]) == 0
    )
    share = float(capsys.readouterr().out.split("ego mask")[1].split("%")[0])
    assert share == pytest.approx(60.0, abs=6.0)
    assert Rig.open(log)["front"].ego_mask[8:].all()  # --dry-run left the log as it was
    # Neither a source nor --overlays: nothing to do is a mistake, not a silent success.
    assert main(["logs", "ego-mask", str(log)]) == 1
    assert "give --polygons, --png or --from-drive" in capsys.readouterr().err


def test_committed_polygon_files_cover_the_real_robots() -> None:
    want = {
        "tradr-2022": ("front", "left", "right", "rear_left", "rear_right", "up"),
        "husky-2022": ("front", "left", "right", "rear"),
        "marv-2024": ("front", "left", "right", "rear"),
    }
    for robot, cams in want.items():
        pf = read_polygon_file(EGO_MASKS / f"{robot}.yaml")
        assert set(pf.cameras) == set(cams) and pf.coordinates == "source"
        for c in cams:
            assert pf.mask(c).shape == pf.camera(c).size[::-1]
    tradr = read_polygon_file(EGO_MASKS / "tradr-2022.yaml")
    # The TRADR images are half robot at the sides and rear, a strip at the front.
    assert 0.05 < tradr.mask("front").mean() < 0.15
    assert min(tradr.mask(c).mean() for c in ("left", "right", "rear_left", "rear_right")) > 0.15
