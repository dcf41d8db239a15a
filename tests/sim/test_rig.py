"""Simulated camera rigs: ``SimConfig.cameras`` renders every camera into one rig log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from vstrong.geometry import se3_inverse
from vstrong.logs import Log, validate
from vstrong.logs.rig import Rig
from vstrong.sim import SimConfig, build_simulation, synthesize
from vstrong.sim.classes import EGO
from vstrong.sim.rig import (
    DECK_HEIGHT,
    GROUND_CLEARANCE,
    PRESETS,
    body_parts,
    camera_pose,
)
from vstrong.utils.errors import ConfigError

SMALL_RIG = dict(frames=3, width=64, height=48, seed=1, future_s=1.0, preview_frames=2)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("rig-logs")
    return {
        c: synthesize(SimConfig(cameras=c, **SMALL_RIG), root / c, progress=False)
        for c in ("front", "ring4")
    }


def test_ring4_log_round_trip(logs):
    out = logs["ring4"]
    assert validate(out).ok, validate(out).error
    doc = yaml.safe_load((out / "log.yaml").read_text())
    assert doc["format_version"] == 2
    assert [m["name"] for m in doc["source"]["rig"]] == list(PRESETS["ring4"])
    assert doc["source"]["config"]["cameras"] == "ring4"
    rig = Rig.open(out)
    assert rig.names == PRESETS["ring4"]
    stamps = [rig[n].timestamps for n in rig.names]
    for t in stamps:
        np.testing.assert_array_equal(t, stamps[0])
    assert len(stamps[0]) == 3
    groups = rig.groups()
    assert len(groups) == 3 and all(set(g.members) == set(rig.names) for g in groups)
    for n in rig.names:
        log = rig[n]
        assert log.load_image(0).shape == (48, 64, 3) and log.has_labels
        assert log.ego_mask.any()  # every ring4 camera sees part of the body
    # Different mounts see different things (not one image written four times).
    images = {n: rig[n].load_image(1).tobytes() for n in rig.names}
    assert len(set(images.values())) == 4
    assert (out / "preview.png").is_file()


def test_one_camera_front_log_is_unchanged(logs):
    """``front`` writes a version-1 log with no trace of the camera setting."""
    out = logs["front"]
    doc = yaml.safe_load((out / "log.yaml").read_text())
    assert doc["format_version"] == 1 and "cameras" not in doc
    assert "cameras" not in doc["source"]["config"] and "rig" not in doc["source"]
    assert not (out / "cameras").exists()


def test_ring4_front_camera_equals_the_one_camera_log(logs):
    one, rig_front = logs["front"], logs["ring4"] / "cameras" / "front"
    files = sorted(
        p.relative_to(one) for d in ("images", "depth", "labels") for p in (one / d).iterdir()
    )
    assert len(files) == 9
    for rel in files:
        assert (one / rel).read_bytes() == (rig_front / rel).read_bytes(), rel
    assert (one / "ego_mask.png").read_bytes() == (rig_front / "ego_mask.png").read_bytes()
    a, b = Log.open(one), Rig.open(logs["ring4"])["front"]
    assert a.meta.T_vehicle_camera.tobytes() == b.meta.T_vehicle_camera.tobytes()
    assert a.meta.camera == b.meta.camera


def test_each_ego_mask_is_where_the_body_is_seen(logs):
    rig = Rig.open(logs["ring4"])
    for n in rig.names:
        log = rig[n]
        for i in range(len(log.timestamps)):
            label = log.load_label(i)
            np.testing.assert_array_equal(log.ego_mask, label == EGO, err_msg=n)
            depth = log.load_depth(i)
            # The body is close: nearer than its own diagonal plus the mast.
            assert np.nanmax(depth[log.ego_mask]) < 4.5


def test_ego_mask_of_a_camera_looking_down_on_the_body(tmp_path):
    """A steep camera over the middle of the body, checked against ray-plane
    intersections worked out here: rays meeting the deck's height well inside the body's
    outline are masked; rays already outside the outline there (above the whole body, and
    moving away from it) are not."""
    rig_file = tmp_path / "top.yaml"
    rig_file.write_text(
        "- {name: top, x: 1.25, y: 0.0, z: 3.5, yaw_deg: 0, pitch_deg: 80, hfov_deg: 110}\n"
    )
    sim = build_simulation(SimConfig(cameras=str(rig_file), frames=1, width=48, height=40))
    ((_, r),) = sim.cameras
    mask = r.ego_mask()
    cam, v = r.camera, sim.vehicle
    u, w = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    rays_c = np.stack([(u - cam.cx) / cam.fx, (w - cam.cy) / cam.fy, np.ones(u.shape)], -1)
    T = r.T_vehicle_camera
    d = rays_c @ T[:3, :3].T
    o = T[:3, 3]

    def hit(z: float) -> np.ndarray:
        s = (z - o[2]) / d[..., 2]
        return o[:2] + s[..., None] * d[..., :2]

    front, rear, half = v.length - v.rear_overhang, -v.rear_overhang, 0.5 * v.width
    deck = hit(DECK_HEIGHT)
    inner = (
        (deck[..., 0] > rear + 0.1)
        & (deck[..., 0] < front - 0.6)
        & (np.abs(deck[..., 1]) < 0.6 * half)
    )
    outer = (
        (deck[..., 0] < rear - 0.05)
        | (deck[..., 0] > front + 0.05)
        | (np.abs(deck[..., 1]) > half + 0.05)
    )
    assert inner.sum() > 100 and outer.sum() > 100
    assert mask[inner].all() and not mask[outer].any()
    out = r.render(sim.frame_pose(0))
    np.testing.assert_array_equal(out.label == EGO, mask)


def test_body_parts_start_with_the_bonnet():
    from vstrong.logs import VehicleGeometry
    from vstrong.sim.render import hood_triangles

    v = VehicleGeometry()
    hood, rest = body_parts(v, 1.9)
    np.testing.assert_array_equal(hood, hood_triangles(v, 1.9))
    # The rest covers the footprint behind the bonnet and hangs to the clearance.
    assert rest[..., 0].min() == pytest.approx(-v.rear_overhang)
    assert rest[..., 2].min() == pytest.approx(GROUND_CLEARANCE)
    assert np.abs(rest[..., 1]).max() <= 0.5 * v.width


def _hand_pose(R_columns: list[list[float]], t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.array(R_columns).T
    T[:3, 3] = t
    return T


def test_side_and_rear_camera_poses_are_the_hand_written_matrices(logs):
    meta = Rig.open(logs["ring4"]).meta
    s, c = np.sin(np.radians(26.0)), np.cos(np.radians(26.0))
    # Columns: where the camera's x (right), y (down), z (forward) point in the vehicle.
    left = _hand_pose([[1, 0, 0], [0, -s, -c], [0, c, -s]], [1.25, 0.5, 1.5])
    right = _hand_pose([[-1, 0, 0], [0, s, -c], [0, -c, -s]], [1.25, -0.5, 1.5])
    s2, c2 = np.sin(np.radians(22.0)), np.cos(np.radians(22.0))
    rear = _hand_pose([[0, 1, 0], [s2, 0, -c2], [-c2, 0, -s2]], [0.1, 0.0, 1.8])
    for name, T in (("left", left), ("right", right), ("rear", rear)):
        np.testing.assert_allclose(meta.rig_camera(name).T_vehicle_camera, T, atol=1e-12)
    # A left camera looks along +y of the vehicle: a point out there projects to the
    # image's middle column.
    p = se3_inverse(left) @ np.array([1.25, 10.0, 0.0, 1.0])
    assert p[2] > 0 and abs(p[0]) < 1e-9
    # Quarter turns are exact.
    assert set(np.unique(camera_pose(0, 0, 1.5, 90, 0)[:3, :3])) <= {-1.0, 0.0, 1.0}


def _check_error(tmp_path: Path, text: str, *needles: str) -> None:
    f = tmp_path / "rig.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        SimConfig(cameras=str(f)).check()
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg, msg
    for n in needles:
        assert n in msg, msg


def test_rig_file_errors(tmp_path):
    ok = "{name: a, x: 1, y: 0, z: 2, yaw_deg: 0, pitch_deg: 10}"
    _check_error(tmp_path, f"- {ok}\n- {{name: b, x: 1, y: 0, z: 2, yawdeg: 0}}\n",
                 "[1].yawdeg", "unknown key")  # fmt: skip
    _check_error(tmp_path, "- {name: a, x: 1, y: 0, z: 2, yaw_deg: 0}\n", "[0]", "pitch_deg")
    _check_error(tmp_path, "- {name: a, x: 1, y: 0, z: 2, yaw_deg: 0, pitch_deg: '10'}\n",
                 "[0].pitch_deg")  # fmt: skip
    _check_error(tmp_path, "- {name: A b, x: 1, y: 0, z: 2, yaw_deg: 0, pitch_deg: 1}\n",
                 "[0]", "lower-case")  # fmt: skip
    _check_error(tmp_path, f"- {ok}\n- {ok}\n", "distinct", "a")
    _check_error(tmp_path, "name: a\n", "list of cameras")
    _check_error(tmp_path, "- [unclosed\n", "not valid YAML")
    _check_error(tmp_path, "- {name: a, x: 1, y: 0, z: 1.0, yaw_deg: 0, pitch_deg: 1}\n",
                 "inside the vehicle body")  # fmt: skip
    with pytest.raises(ConfigError, match="does not exist"):
        SimConfig(cameras=str(tmp_path / "missing.yaml")).check()


def test_camera_lists_and_presets():
    cfg = SimConfig(cameras="front, rear")
    assert [m.name for m in cfg.rig()] == ["front", "rear"] and cfg.is_rig
    assert [m.name for m in SimConfig(cameras="ring6").rig()] == list(PRESETS["ring6"])
    assert not SimConfig().is_rig
    front = SimConfig(camera_x=1.5, camera_height=2.0, camera_pitch_deg=5.0).rig()[0]
    assert (front.x, front.z, front.pitch_deg, front.width) == (1.5, 2.0, 5.0, 320)
    for bad, needle in (("front,sky", "unknown camera 'sky'"), ("front,,left", "empty"),
                        ("left,left", "distinct")):  # fmt: skip
        with pytest.raises(ConfigError, match=needle):
            SimConfig(cameras=bad).check()
    # The front camera of a rig is the camera_* settings: one line naming them.
    with pytest.raises(ConfigError, match=r"camera_x / camera_height.*within 20 m"):
        SimConfig(cameras="ring4", camera_x=30.0).check()
    SimConfig(camera_x=30.0).check()  # a one-camera log accepts it, as it always did


def test_synth_help_explains_cameras(capsys):
    from vstrong.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["synth", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--cameras" in text and "ring4" in text and "YAML" in text


def test_synth_command_writes_a_two_camera_rig(tmp_path, capsys):
    from vstrong.cli.main import main

    out = tmp_path / "two"
    args = ["synth", "--cameras", "front,left", "--frames", "2", "--width", "32"]
    rc = main([*args, "--height", "24", "--quiet", "--out", str(out)])
    assert rc == 0 and "cameras front,left" in capsys.readouterr().out
    rig = Rig.open(out)
    assert rig.names == ("front", "left") and validate(out).ok
    rc = main(["synth", "--cameras", "front,moon", "--frames", "2", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc != 0 and "unknown camera 'moon'" in err and len(err.strip().splitlines()) == 1


def test_rig_file_cameras_keep_their_own_image_sizes(tmp_path):
    rig_file = tmp_path / "mixed.yaml"
    rig_file.write_text(
        "- {name: front, x: 2.0, y: 0.0, z: 1.8, yaw_deg: 0, pitch_deg: 12}\n"
        "- {name: back2, x: 0.1, y: 0.0, z: 1.9, yaw_deg: 180, pitch_deg: 20,\n"
        "   width: 40, height: 24, hfov_deg: 100}\n"
    )
    cfg = SimConfig(cameras=str(rig_file), frames=2, width=48, height=32, preview_frames=1)
    out = synthesize(cfg, tmp_path / "log", progress=False)
    rig = Rig.open(out)
    assert rig.names == ("front", "back2") and validate(out).ok
    assert rig["front"].load_image(1).shape == (32, 48, 3)
    assert rig["back2"].load_image(1).shape == (24, 40, 3)
    back = rig["back2"].meta.camera
    assert back.fx == pytest.approx(20.0 / np.tan(np.radians(50.0)))
    doc = yaml.safe_load((out / "log.yaml").read_text())
    assert doc["source"]["rig"][1] == {
        "name": "back2", "x": 0.1, "y": 0.0, "z": 1.9, "yaw_deg": 180.0,
        "pitch_deg": 20.0, "width": 40, "height": 24, "hfov_deg": 100.0,
    }  # fmt: skip
    # The preview: one row per camera, the narrower one padded.
    import cv2

    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet.shape[:2] == (32 + 4 + 24, 3 * 48 + 8)
    assert (sheet[36:, 3 * 40 + 8 :] == 255).all()


def test_every_known_camera_sees_the_ground_near_the_vehicle():
    """The image centre of each known camera meets flat ground within 10 m, in the
    camera's own direction."""
    for m in SimConfig(cameras="ring6").rig():
        T = camera_pose(m.x, m.y, m.z, m.yaw_deg, m.pitch_deg)
        d = T[:3, 2]  # the optical axis in the vehicle frame
        assert d[2] < 0, m.name
        p = T[:3, 3] + d * (-T[2, 3] / d[2])
        reach = np.hypot(p[0] - m.x, p[1] - m.y)
        assert 1.0 < reach < 10.0, (m.name, reach)
        yaw = np.radians(m.yaw_deg)
        assert np.dot(d[:2], [np.cos(yaw), np.sin(yaw)]) > 0.99 * np.hypot(*d[:2]), m.name


def test_numba_and_numpy_render_every_rig_camera_alike():
    import copy

    from vstrong.sim.raster import numba_available

    if not numba_available():
        pytest.skip("numba missing")
    cfg = SimConfig(frames=2, cameras="ring4", width=48, height=36, backend="numba")
    sim = build_simulation(cfg)
    for name, r in sim.cameras:
        slow = copy.copy(r)
        slow.backend = "numpy"
        a, b = (x.render(sim.frame_pose(1), frame_seed=3) for x in (r, slow))
        for field in ("rgb", "depth", "label"):
            assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), (name, field)
        np.testing.assert_array_equal(r.ego_mask(), slow.ego_mask())
