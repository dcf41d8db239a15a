"""Labels in every camera of a rig: side and rear cameras against hand-computed pinhole
projections, the past wheel track, the per-camera cache, the ego-mask check and the CLI."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
from labels_scenes import ONTOLOGY, Scene, straight_poses

from vstrong.cli.main import main
from vstrong.geometry import CameraIntrinsics, make_se3, rotation_about_z
from vstrong.labels import (
    BEHIND,
    OUTSIDE,
    VISIBLE,
    FootprintConfig,
    FrameFootprints,
    FrameIndexError,
    LabelConfig,
    ProposerConfig,
    SkipFrame,
    compute_frame_labels,
    create_proposer,
    ego_footprint_check,
    ego_mask_warning,
    ensure_labels,
    footprint_labels,
    horizon_poses,
    past_poses,
)
from vstrong.logs import DepthSpec, LogMeta, LogWriter, Rig, VehicleGeometry
from vstrong.logs.format import rig_camera

GOLDEN = Path(__file__).parent / "golden"
UP = np.array([0.0, 0.0, 1.0])
HEIGHT = 1.5
NONE = LabelConfig(proposer=ProposerConfig(name="none"))


def mount(position: tuple[float, float, float], forward: tuple[float, float, float]) -> np.ndarray:
    """T_vehicle_camera of a level camera at ``position`` whose optical axis is ``forward``
    (a horizontal vehicle-frame direction): optical x right, y down, z forward."""
    z = np.asarray(forward, dtype=np.float64)
    x = np.cross(z, UP)
    y = np.cross(z, x)
    return make_se3(np.stack([x, y, z], axis=1), position)


def flat_depth(cam: CameraIntrinsics, T_vehicle_camera: np.ndarray) -> np.ndarray:
    """(H, W) depth of flat ground z = 0 seen by a level, undistorted camera (NaN above
    the horizon): a pixel's ray (x, y, 1) meets the ground where y * Z = camera height."""
    v = np.arange(cam.height, dtype=np.float64)[:, None]
    yn = (v - cam.cy) / cam.fy
    with np.errstate(divide="ignore"):
        z = np.where(yn > 0, T_vehicle_camera[2, 3] / yn, np.nan)
    return np.broadcast_to(z, (cam.height, cam.width)).astype(np.float32)


def ground_points(cam: CameraIntrinsics, T_vehicle_camera: np.ndarray) -> np.ndarray:
    """(H, W, 2) vehicle-frame (x, y) of the ground each pixel centre sees (NaN above
    the horizon), for a level undistorted camera."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height))
    Z = flat_depth(cam, T_vehicle_camera).astype(np.float64)
    p_cam = np.stack([(u - cam.cx) / cam.fx * Z, (v - cam.cy) / cam.fy * Z, Z], axis=-1)
    return (p_cam @ T_vehicle_camera[:3, :3].T + T_vehicle_camera[:3, 3])[..., :2]


def hand_state(
    X: np.ndarray, Y: np.ndarray, Z: np.ndarray, cam: CameraIntrinsics, k1: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel and state of camera-frame points by hand (pinhole, optional k1 radial)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = X / Z, Y / Z
    radial = 1 + k1 * (x * x + y * y)
    u, v = cam.cx + cam.fx * x * radial, cam.cy + cam.fy * y * radial
    inside = (u >= -0.5) & (u < cam.width - 0.5) & (v >= -0.5) & (v < cam.height - 0.5)
    state = np.where(Z <= 0.3, BEHIND, np.where(inside, VISIBLE, OUTSIDE))
    return np.stack([u, v], axis=-1), state


# ----------------------------------------------------------- side camera, left turn
R_TURN, TRACK, RATE = 10.0, 1.6, 10.0
SIDE_CAM = CameraIntrinsics(160, 120, 100.3, 100.7, 79.63, 59.57)
# Looking along vehicle +y (left) from above the left wheels: optical x = vehicle +x.
SIDE = mount((0.5, 0.9, HEIGHT), (0.0, 1.0, 0.0))


def turning_poses(n: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """A constant left turn of radius 10 m at 2 m/s: yaw rate 0.2 rad/s, poses at 10 Hz."""
    t = np.arange(n) / RATE
    yaw = 2.0 / R_TURN * t
    xyz = np.stack([R_TURN * np.sin(yaw), R_TURN * (1 - np.cos(yaw)), 0 * t], axis=1)
    return t, make_se3(rotation_about_z(yaw), xyz)


def _side_footprint(cam: CameraIntrinsics, horizon: int):
    t, T = turning_poses()
    cfg = FootprintConfig(horizon=horizon)
    times, H = horizon_poses(t, T, 3.0, cfg)  # a pose-table sample: the pose is exact
    fp = footprint_labels(H, SIDE, cam, TRACK, flat_depth(SIDE_CAM, SIDE), None, cfg, times)
    # By hand: in the frame's vehicle frame the turn's centre is (0, R); after turning by
    # phi a wheel at radius r from it stands at (r sin phi, R - r cos phi, 0).
    phi = 2.0 / R_TURN * (times - 3.0)
    r = np.array([R_TURN - TRACK / 2, R_TURN + TRACK / 2])[:, None]
    px, py = r * np.sin(phi), R_TURN - r * np.cos(phi)
    X, Y, Z = px - SIDE[0, 3], HEIGHT + 0 * px, py - SIDE[1, 3]
    return fp, phi, (X, Y, Z)


def test_side_camera_traces_of_a_left_turn_match_the_pinhole_by_hand():
    # 640 samples: more than one full turn, so the track leaves the image (and passes
    # behind the camera) and comes back into it.
    fp, phi, (X, Y, Z) = _side_footprint(SIDE_CAM, 640)
    uv, state = hand_state(X, Y, Z, SIDE_CAM)
    np.testing.assert_array_equal(fp.traces.state, state)
    seen = state == VISIBLE
    np.testing.assert_allclose(fp.traces.uv[seen], uv[seen], atol=1e-3)
    assert np.isnan(fp.traces.uv[state == BEHIND]).all()  # culled, never wrapped round
    runs = np.flatnonzero(np.diff(seen[0].astype(int)) == 1)
    assert len(runs) >= 2 and (state == BEHIND).any() and (state == OUTSIDE).any()

    # The mask is the annulus between the wheel circles, over the turn's angles whose
    # segment is seen whole: ground is a plane, so its quadrilaterals map onto image
    # quadrilaterals exactly and each pixel centre's ground point says where it belongs.
    g = ground_points(SIDE_CAM, SIDE)
    rho = np.hypot(g[..., 0], g[..., 1] - R_TURN)
    ang = np.mod(np.arctan2(g[..., 0], R_TURN - g[..., 1]), 2 * np.pi)
    valid = seen[0, :-1] & seen[0, 1:] & seen[1, :-1] & seen[1, 1:]
    lo, hi = np.mod(phi[:-1][valid], 2 * np.pi), np.mod(phi[1:][valid], 2 * np.pi)
    keep = hi > lo  # a segment across 2 pi is left out of the reference (none here)
    lo, hi = lo[keep], hi[keep]
    eps, d = 0.01, 1e-4
    strict = (rho > R_TURN - TRACK / 2 + eps) & (rho < R_TURN + TRACK / 2 - eps)
    strict &= ((ang[..., None] > lo + d) & (ang[..., None] < hi - d)).any(-1)
    loose = (rho > R_TURN - TRACK / 2 - eps) & (rho < R_TURN + TRACK / 2 + eps)
    loose &= ((ang[..., None] >= lo - d) & (ang[..., None] <= hi + d)).any(-1)
    assert strict.sum() > 100
    assert not (strict & ~fp.traj_mask).any() and not (fp.traj_mask & ~loose).any()


def test_side_camera_traces_with_lens_distortion_match_by_hand():
    cam = replace(SIDE_CAM, distortion=(-0.05, 0.0, 0.0, 0.0))
    fp, _, (X, Y, Z) = _side_footprint(cam, 300)
    uv, state = hand_state(X, Y, Z, cam, k1=-0.05)
    # k1 < 0 folds back beyond r = 1 / sqrt(3 |k1|): such points are outside the model.
    with np.errstate(invalid="ignore"):
        folded = np.hypot(X / Z, Y / Z) >= 1 / np.sqrt(3 * 0.05)
    state = np.where((state == VISIBLE) & folded, OUTSIDE, state)
    np.testing.assert_array_equal(fp.traces.state, state)
    seen = state == VISIBLE
    assert seen.sum() > 50
    np.testing.assert_allclose(fp.traces.uv[seen], uv[seen], atol=1e-3)


# ----------------------------------------------------------------- rear camera
REAR_CAM = CameraIntrinsics(80, 60, 50.2, 50.4, 39.61, 29.57)
REAR = mount((-0.45, 0.0, HEIGHT), (-1.0, 0.0, 0.0))  # optical x = vehicle +y


def test_rear_camera_gets_no_future_footprint_driving_straight():
    t, T = straight_poses(420)
    times, H = horizon_poses(t, T, 10.0, FootprintConfig())
    depth = flat_depth(REAR_CAM, REAR)
    fp = footprint_labels(H, REAR, REAR_CAM, TRACK, depth, None, FootprintConfig(), times)
    assert (fp.traces.state == BEHIND).all() and not fp.traj_mask.any()


def test_rear_camera_past_track_lands_on_the_pixels_by_hand():
    t, T = straight_poses(420)  # 2 m/s along +x
    cfg = FootprintConfig(past_horizon_s=5.0)
    times, P = past_poses(t, T, 10.0, cfg)
    np.testing.assert_allclose(times, 10.0 - np.arange(51) / RATE)
    depth = flat_depth(REAR_CAM, REAR)
    fp = footprint_labels(P, REAR, REAR_CAM, TRACK, depth, None, cfg, times)
    # By hand: j samples back the wheels are at x = -0.2 j, y = +-0.8; the camera at
    # x = -0.45 looks along -x, so Z = -0.45 + 0.2 j, X = y, Y = 1.5.
    Z = np.broadcast_to(-0.45 + 0.2 * np.arange(51), (2, 51))
    X = np.array([[TRACK / 2], [-TRACK / 2]]) + 0 * Z
    uv, state = hand_state(X, HEIGHT + 0 * Z, Z, REAR_CAM)
    np.testing.assert_array_equal(fp.traces.state, state)
    seen = state == VISIBLE
    np.testing.assert_allclose(fp.traces.uv[seen], uv[seen], atol=1e-3)
    first = int(np.flatnonzero(seen.all(axis=0))[0])  # nearest sample seen whole
    assert first == 15  # Z = 2.55 m: nearer ones fall below the image
    g = ground_points(REAR_CAM, REAR)
    near, far = -0.2 * first, -10.0
    eps = 0.01
    strict = (np.abs(g[..., 1]) < 0.8 - eps) & (g[..., 0] < near - eps) & (g[..., 0] > far + eps)
    loose = (np.abs(g[..., 1]) < 0.8 + eps) & (g[..., 0] < near + eps) & (g[..., 0] > far - eps)
    assert strict.sum() > 100
    assert not (strict & ~fp.traj_mask).any() and not (fp.traj_mask & ~loose).any()


def test_past_track_starts_with_the_pose_table():
    t, T = straight_poses(420)
    times, P = past_poses(t, T, 2.05, FootprintConfig(past_horizon_s=5.0))
    assert times[0] == 2.05 and times[-1] == 0.0 and len(times) == 22
    np.testing.assert_allclose(P[:, 0, 3], 2.0 * times)
    times, _ = past_poses(t, T, 2.0, FootprintConfig())  # off: the frame's pose alone
    assert times.tolist() == [2.0]


def test_no_past_track_gives_the_labels_of_before_bit_for_bit(flat_log, tmp_path):
    # Written by the label code before the past track existed (frame 1 of flat_log).
    golden = (GOLDEN / "flat-frame1-none.npz").read_bytes()
    for cfg in (NONE, replace(NONE, footprint=FootprintConfig(past_horizon_s=0.0))):
        fl = compute_frame_labels(flat_log, 1, cfg, None)
        assert fl.past_mask is None
        assert fl.save(tmp_path / "f.npz").read_bytes() == golden
    assert LabelConfig().cache_key() == "classical-bca278b61c64"  # caches stay valid
    assert NONE.cache_key() == "none-52c1cd459974"
    past = replace(NONE, footprint=FootprintConfig(past_horizon_s=2.0))
    assert past.cache_key() != NONE.cache_key()


# ------------------------------------------------------------------- rig logs
@dataclass
class MountedScene(Scene):
    """The analytic scene seen by a camera at any mount (labels_scenes renders it)."""

    mount: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def T_vehicle_camera(self) -> np.ndarray:
        return self.mount


RIG_MOUNTS = {
    "front": mount((3.0, 0.0, HEIGHT), (1.0, 0.0, 0.0)),
    "left": mount((0.5, 0.9, HEIGHT), (0.0, 1.0, 0.0)),
    "rear": REAR,
}


def write_rig(
    out: Path,
    mounts: dict[str, np.ndarray] = RIG_MOUNTS,
    ego: dict[str, np.ndarray] | None = None,
    frame_times: tuple[float, ...] = (2.0, 3.0, 4.0),
) -> Path:
    """A straight drive (2 m/s) on flat ground seen by several cameras of one rig."""
    scenes = {n: MountedScene(80, 60, 50.2, 50.4, mount=m) for n, m in mounts.items()}
    cams = tuple(rig_camera(n, s.camera, s.mount) for n, s in scenes.items())
    first = next(iter(scenes.values()))
    meta = LogMeta(
        camera=first.camera,
        T_vehicle_camera=first.mount,
        name="rig",
        cameras=cams,
        camera_name=cams[0].name,
        ontology=ONTOLOGY,
        vehicle=VehicleGeometry(track_width=TRACK),
        depth=DepthSpec("npy"),
    )
    t, T = straight_poses(420)
    with LogWriter(out, meta) as w:
        for name, scene in scenes.items():
            for k, ft in enumerate(frame_times):
                rgb, depth, cls = scene.render(T[round(ft * RATE)], seed=k)
                w.add_frame(ft, rgb, depth, cls, camera=name)
            if ego and name in ego:
                w.set_ego_mask(ego[name], camera=name)
        w.set_poses(t, T)
    return out


@pytest.fixture(scope="module")
def rig_log(tmp_path_factory) -> Path:
    return write_rig(tmp_path_factory.mktemp("rig") / "log")


def test_each_camera_gets_what_it_sees(rig_log):
    rig = Rig.open(rig_log)
    past = replace(NONE, footprint=FootprintConfig(past_horizon_s=5.0))
    front = compute_frame_labels(rig["front"], 1, past, None)
    assert front.future_footprint.sum() > 200 and not front.past_footprint.any()
    with pytest.raises(SkipFrame, match="0 usable pixels"):
        compute_frame_labels(rig["rear"], 1, NONE, None)  # looks back: no future
    rear = compute_frame_labels(rig["rear"], 1, past, None)
    assert not rear.future_footprint.any() and rear.past_footprint.sum() > 100
    assert (rear.traj_mask == rear.past_footprint).all()
    # The left camera stands above the left wheels looking left: a straight track (both
    # wheels at y <= 0.8 < 0.9) lies behind its image plane, culled, not wrapped round.
    with pytest.raises(SkipFrame, match="0 visible"):
        compute_frame_labels(rig["left"], 1, past, None)


def test_the_past_track_leaves_a_camera_that_sees_none_of_it_unchanged(rig_log):
    # Nothing of the option reaches a forward camera's labels, mask proposal included.
    front = Rig.open(rig_log)
    cfg = LabelConfig()
    past = replace(cfg, footprint=FootprintConfig(past_horizon_s=5.0))
    proposer = create_proposer(cfg.proposer)
    a = compute_frame_labels(front["front"], 1, cfg, proposer).to_arrays()
    b = compute_frame_labels(front["front"], 1, past, proposer).to_arrays()
    assert a["has_mask"] and not np.unpackbits(b.pop("past_mask")).any()
    assert np.array_equal(np.unpackbits(b.pop("future_mask")), np.unpackbits(a["traj_mask"]))
    b.pop("past_trace_uv"), b.pop("past_trace_state")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_the_ground_plane_takes_the_past_poses_only_where_the_future_is_too_short():
    t, T = straight_poses(420)
    cfg = FootprintConfig(past_horizon_s=5.0)
    _, future = horizon_poses(t, T, 10.0, cfg)
    _, past = past_poses(t, T, 10.0, cfg)
    fp = footprint_labels(future, REAR, REAR_CAM, TRACK, flat_depth(REAR_CAM, REAR), None, cfg)
    long = FrameFootprints(future, np.zeros((1, 1)), fp, past, fp)
    assert long.ground_poses is future  # 60 m ahead: the future alone
    short = FrameFootprints(future[:5], np.zeros((1, 1)), fp, past, fp)  # 0.8 m ahead
    np.testing.assert_array_equal(short.ground_poses, np.concatenate([future[:5], past[1:]]))
    assert FrameFootprints(future[:5], np.zeros((1, 1)), fp).ground_poses.shape == (5, 4, 4)


def test_the_left_camera_never_reuses_the_front_cameras_cache(tmp_path):
    # Two cameras with the same calibration, mount and frame times: only the view differs.
    same = {"front": RIG_MOUNTS["front"], "left": RIG_MOUNTS["front"]}
    rig = Rig.open(write_rig(tmp_path / "log", same))
    front = ensure_labels(rig["front"], NONE, cache_dir=tmp_path / "cache", progress=False)
    left = ensure_labels(rig["left"], NONE, cache_dir=tmp_path / "cache", progress=False)
    assert front.folder != left.folder and left.computed == len(rig["left"]) == 3
    again = ensure_labels(rig["left"], NONE, cache_dir=tmp_path / "cache", progress=False)
    assert again.folder == left.folder and again.computed == 0
    with pytest.raises(FrameIndexError, match=r"out of range for .*log camera left with 3"):
        ensure_labels(rig["left"], NONE, cache_dir=tmp_path / "cache", frames=[3])


def test_ego_mask_check_names_the_camera_whose_footprint_lands_on_its_body(tmp_path):
    low = mount((0.0, 0.0, HEIGHT), (1.0, 0.0, 0.0)) @ make_se3(
        np.array([[1.0, 0, 0], [0, np.cos(0.6), np.sin(0.6)], [0, -np.sin(0.6), np.cos(0.6)]]),
        [0.0, 0.0, 0.0],
    )  # pitched 0.6 rad down from above the rear axle: sees the ground under the body
    hood = np.zeros((60, 80), bool)
    hood[45:] = True
    mounts = {"front": RIG_MOUNTS["front"], "hood": low, "bare": low}
    rig = Rig.open(write_rig(tmp_path / "log", mounts, ego={"hood": hood}))
    checks = {lg.camera_name: ego_footprint_check(lg) for lg in rig}
    assert checks["front"].frames == 3 and checks["front"].body_pixels == 0
    assert ego_mask_warning(checks["front"]) is None  # starts beyond the bumper
    assert checks["hood"].on_ego_share > 0.05 and checks["hood"].ego_mask_share == 0.25
    warning = ego_mask_warning(checks["hood"])
    assert warning is not None and warning.startswith("camera hood:")
    assert "draw or fix this camera's ego mask" in warning
    bare = checks["bare"]
    assert bare.ego_mask_share == 0 and bare.body_share > 0.05
    assert "camera bare: no ego mask" in str(ego_mask_warning(bare))
    # A mask that only covers a sliver of the footprint is fine.
    assert ego_mask_warning(replace(checks["hood"], future_on_ego=1)) is None


def test_cli_labels_every_camera_of_a_rig(rig_log, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["labels", "--log", str(rig_log), "--out", str(out), "--quiet"]
    args += ["--cache-dir", str(tmp_path / "cache"), "--proposer", "none", "--overlays", "1"]
    assert main([*args, "--past-horizon", "5"]) == 0
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["cameras.json", "front", "left", "rear"]
    assert (out / "rear" / "summary.json").is_file() and (out / "front" / "overlays").is_dir()
    report = json.loads((out / "cameras.json").read_text())["cameras"]
    assert report["front"]["frames_with_future"] == 1.0
    assert report["rear"]["frames_with_future"] == 0.0
    assert report["rear"]["frames_with_past"] == 1.0
    assert report["rear"]["past_precision"] == 1.0 and report["front"]["future_precision"] == 1.0
    assert report["rear"]["ego_check"]["warning"] is None
    assert "camera rear:" in printed and "with past positives 100%" in printed
    assert main([*args, "--cameras", "rear"]) == 0  # replaces the previous output
    assert sorted(p.name for p in out.iterdir()) == ["cameras.json", "rear"]
    rear = json.loads((out / "cameras.json").read_text())["cameras"]["rear"]
    assert rear["labelled"] == 0 and rear["frames_with_past"] == 0.0
    assert main([*args, "--past-horizon", "-1"]) == 1
    assert "--past-horizon must be seconds >= 0" in capsys.readouterr().err
    for bad in ("-1", "0", "nan"):  # one line naming the flag, before any work
        assert main([*args, "--horizon", bad]) == 1
        assert "--horizon must be a positive finite number" in capsys.readouterr().err
