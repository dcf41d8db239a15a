"""The several-camera runtime: one fused map equal to the one-camera maps where the cameras
see disjoint ground, the pooled mean where they overlap, newest wins per camera, per-camera
refusals, and one batched prediction per step equal to predicting one by one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.runtime._helpers import Pred, camera, down_camera, small_config
from tests.support.models import save_tiny_checkpoint
from vstrong.runtime import ImageFrame, PoseSample, Runtime, RuntimeConfig
from vstrong.runtime.rig import CameraSpec, RigOutput, RigRuntime

CAM_A = camera(frame_id="a")
CAM_B = camera(frame_id="b")


def gradient_cost(img: np.ndarray) -> np.ndarray:
    """A cost that varies over the image (its red channel), so cells get different values."""
    return img[..., 0].astype(np.float32) / 255.0


class BatchPredictor:
    """Predicts ``gradient_cost`` of a list of images; records each call's batch size."""

    def __init__(self) -> None:
        self.batches: list[int] = []

    def __call__(self, images: object) -> object:
        if isinstance(images, np.ndarray) and images.ndim == 3:
            return Pred(gradient_cost(images))
        batch = list(images)  # type: ignore[call-overload]
        self.batches.append(len(batch))
        return [Pred(gradient_cost(img)) for img in batch]


def image(cam_value: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 40, (CAM_A.height, CAM_A.width, 3)).astype(np.uint8)
    img[..., 0] += np.uint8(cam_value)
    return img


def add_poses(
    rt: Runtime | RigRuntime, stamps: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8)
) -> None:
    for t in stamps:
        T = np.eye(4)
        T[0, 3] = 0.2 * t  # moving forward, so each frame has its own interpolated pose
        rt.add_pose(PoseSample(t, T))


def rig(xa: float, xb: float, **kw: object) -> RigRuntime:
    specs = [CameraSpec("a", down_camera(xa)), CameraSpec("b", down_camera(xb))]
    return RigRuntime(BatchPredictor(), specs, small_config(), **kw)  # type: ignore[arg-type]


def one_camera(x: float, cam_image: np.ndarray, stamp: float, cam: object) -> Runtime:
    rt = Runtime(BatchPredictor(), down_camera(x), small_config())
    add_poses(rt)
    assert rt.process(ImageFrame(stamp, cam_image, cam)) is not None  # type: ignore[arg-type]
    return rt


def test_disjoint_cameras_fuse_to_the_union_of_the_one_camera_maps() -> None:
    img_a, img_b = image(10, 0), image(200, 1)
    r = rig(2.0, -2.0)  # 1.9 m x 1.4 m footprints 4 m apart
    add_poses(r)
    r.add_frame(ImageFrame(0.5, img_a, CAM_A))
    r.add_frame(ImageFrame(0.6, img_b, CAM_B))
    out = r.step()
    assert isinstance(out, RigOutput)
    fused_a = one_camera(2.0, img_a, 0.5, CAM_A)._rolling.costmap()[0]  # type: ignore[union-attr]
    fused_b = one_camera(-2.0, img_b, 0.6, CAM_B)._rolling.costmap()[0]  # type: ignore[union-attr]
    seen_a, seen_b = np.isfinite(fused_a), np.isfinite(fused_b)
    assert seen_a.sum() > 4 and seen_b.sum() > 4 and not (seen_a & seen_b).any()
    np.testing.assert_array_equal(out.cost[seen_a], fused_a[seen_a])
    np.testing.assert_array_equal(out.cost[seen_b], fused_b[seen_b])
    assert np.isnan(out.cost[~seen_a & ~seen_b]).all()
    # stamped with the newest frame, its pose; each camera's cost image
    assert out.stamp == 0.6 and out.camera == "b" and list(out.cameras) == ["a", "b"]
    assert out.T_odom_base[0, 3] == pytest.approx(0.12)
    assert out.cameras["a"].T_odom_base[0, 3] == pytest.approx(0.1)
    np.testing.assert_array_equal(out.cameras["a"].cost_image, gradient_cost(img_a))
    assert out.cameras["b"].camera_frame_id == "b"
    assert r.predictor.batches == [2]  # type: ignore[attr-defined]


def test_overlapping_cameras_fuse_to_the_pooled_pixel_mean() -> None:
    img_a, img_b = image(10, 2), image(200, 3)
    r = rig(0.0, 0.5)  # footprints overlap over 1.4 m of their 1.9 m
    add_poses(r)
    r.add_frame(ImageFrame(0.5, img_a, CAM_A))
    r.add_frame(ImageFrame(0.5, img_b, CAM_B))
    out = r.step()
    assert out is not None
    ra, rb = one_camera(0.0, img_a, 0.5, CAM_A), one_camera(0.5, img_b, 0.5, CAM_B)
    ca, wa = ra._rolling.costmap()[0], ra._rolling.weights  # type: ignore[union-attr]
    cb, wb = rb._rolling.costmap()[0], rb._rolling.weights  # type: ignore[union-attr]
    both = (wa > 0) & (wb > 0)
    assert both.sum() >= 4
    expect = (np.nan_to_num(ca) * wa + np.nan_to_num(cb) * wb) / np.maximum(wa + wb, 1)
    np.testing.assert_allclose(out.cost[both], expect[both], rtol=1e-5)
    # each of the two values pulls the overlap: strictly between the cameras' own values
    assert ((out.cost[both] - ca[both]) * (out.cost[both] - cb[both]) < 0).all()


def test_newest_frame_wins_per_camera() -> None:
    r = rig(2.0, -2.0)
    add_poses(r)
    r.add_frame(ImageFrame(0.2, image(0, 0), CAM_A))
    r.add_frame(ImageFrame(0.4, image(0, 1), CAM_A))
    r.add_frame(ImageFrame(0.3, image(0, 2), CAM_B))
    out = r.step()
    assert out is not None and {n: c.stamp for n, c in out.cameras.items()} == {"b": 0.3, "a": 0.4}
    assert r.camera_stats["a"].replaced == 1 and r.camera_stats["b"].replaced == 0
    assert r.stats.processed == 2 and r.stats.frames_in == 3 and r.stats.poses_in == 5
    assert r.step() is None  # nothing pending


def test_a_camera_waiting_for_odometry_does_not_hold_back_the_others() -> None:
    r = rig(2.0, -2.0)
    add_poses(r, (0.0, 0.2, 0.4, 0.6))
    r.add_frame(ImageFrame(0.5, image(0, 0), CAM_A))
    r.add_frame(ImageFrame(0.7, image(0, 1), CAM_B))  # newer than the newest pose
    out = r.step()
    assert out is not None and list(out.cameras) == ["a"] and "b" in r.pending
    r.add_pose(PoseSample(0.8, np.eye(4)))
    out = r.step()
    assert out is not None and list(out.cameras) == ["b"] and r.steps == 2


def test_a_camera_with_a_bad_ego_mask_size_is_skipped_with_its_reason() -> None:
    messages: list[str] = []
    from vstrong.runtime import RateLimitedLog

    specs = [
        CameraSpec("a", down_camera(2.0)),
        CameraSpec("b", down_camera(-2.0), ego_mask=np.ones((10, 10), bool)),
    ]
    r = RigRuntime(
        BatchPredictor(), specs, small_config(), log=RateLimitedLog(sink=messages.append)
    )
    add_poses(r)
    r.add_frame(ImageFrame(0.5, image(0, 0), CAM_A))
    r.add_frame(ImageFrame(0.5, image(0, 1), CAM_B))
    out = r.step()
    assert out is not None and list(out.cameras) == ["a"]
    assert r.last_skip == {"a": None, "b": "ego_mask_size"}
    assert r.camera_stats["b"].skipped_ego_mask_size == 1 and r.camera_stats["a"].skipped == 0
    assert any(m.startswith("camera b: ") and "ego mask" in m for m in messages)


def test_each_camera_has_its_own_ego_mask() -> None:
    mask = np.zeros((CAM_A.height, CAM_A.width), bool)
    mask[:, : CAM_A.width // 2] = True
    specs = [CameraSpec("a", down_camera(2.0), ego_mask=mask), CameraSpec("b", down_camera(-2.0))]
    r = RigRuntime(BatchPredictor(), specs, small_config())
    add_poses(r)
    r.add_frame(ImageFrame(0.5, image(0, 0), CAM_A))
    r.add_frame(ImageFrame(0.5, image(0, 1), CAM_B))
    r.step()
    w = r._rolling.weights  # type: ignore[union-attr]
    ra = one_camera(2.0, image(0, 0), 0.5, CAM_A)._rolling.weights  # type: ignore[union-attr]
    rb = one_camera(-2.0, image(0, 1), 0.5, CAM_B)._rolling.weights  # type: ignore[union-attr]
    assert w.sum() == pytest.approx(ra.sum() / 2 + rb.sum())


def test_decay_is_applied_once_per_step_not_per_camera() -> None:
    specs = [CameraSpec("a", down_camera(2.0)), CameraSpec("b", down_camera(-2.0))]
    cfg = RuntimeConfig(costmap=small_config().costmap, decay=0.5)
    r = RigRuntime(BatchPredictor(), specs, cfg)
    r.add_pose(PoseSample(0.0, np.eye(4)))
    r.add_pose(PoseSample(0.2, np.eye(4)))
    r.add_pose(PoseSample(0.4, np.eye(4)))
    r.add_frame(ImageFrame(0.2, image(0, 0), CAM_A))
    r.add_frame(ImageFrame(0.2, image(0, 1), CAM_B))
    r.step()
    w1 = r._rolling.weights  # type: ignore[union-attr]
    r.add_frame(ImageFrame(0.4, image(0, 2), CAM_A))
    r.step()
    w2 = r._rolling.weights  # type: ignore[union-attr]
    only_b = w1 > 0
    only_b &= np.isclose(w2, w1 * 0.5)
    assert only_b.sum() > 4  # B's cells forgot once (0.5), not once per camera (0.25)


def test_unknown_camera_frames_are_counted_and_dropped() -> None:
    r = rig(2.0, -2.0)
    add_poses(r)
    r.add_frame(ImageFrame(0.5, image(0, 0), camera(frame_id="c")))
    r.add_frame(ImageFrame(0.5, image(0, 0), CAM_A), camera="nope")
    assert r.unknown_camera == 2 and r.step() is None


def test_the_rig_refuses_duplicate_names_and_bad_extrinsics() -> None:
    with pytest.raises(ValueError, match="names must differ"):
        RigRuntime(BatchPredictor(), [CameraSpec("a", np.eye(4))] * 2)
    with pytest.raises(ValueError, match="camera 'a': T_base_camera"):
        RigRuntime(BatchPredictor(), [CameraSpec("a", np.diag([1.0, 1, -1, 1]))])


def test_an_unbatched_predictor_result_is_refused_clearly() -> None:
    specs = [CameraSpec("a", down_camera(2.0))]
    r = RigRuntime(lambda imgs: Pred(np.zeros((48, 64), np.float32)), specs, small_config())
    add_poses(r)
    r.add_frame(ImageFrame(0.5, image(0, 0), CAM_A))
    with pytest.raises(TypeError, match="batched=False"):
        r.step()


@pytest.fixture(scope="module")
def tiny_predictor(tmp_path_factory: pytest.TempPathFactory) -> object:
    from vstrong.inference import Predictor

    folder = save_tiny_checkpoint(tmp_path_factory.mktemp("model") / "run", 64, 48)
    return Predictor.from_checkpoint(folder, backend="torch")


def test_batched_prediction_equals_one_by_one(tiny_predictor: object) -> None:
    specs = [CameraSpec("a", down_camera(2.0)), CameraSpec("b", down_camera(-2.0))]
    outs = []
    for batched in (True, False):
        r = RigRuntime(tiny_predictor, specs, small_config(), batched=batched)  # type: ignore[arg-type]
        add_poses(r)
        r.add_frame(ImageFrame(0.5, image(30, 0), CAM_A))
        r.add_frame(ImageFrame(0.6, image(90, 1), CAM_B))
        outs.append(r.step())
    batched_out, single_out = outs
    assert batched_out is not None and single_out is not None
    for name in ("a", "b"):
        np.testing.assert_allclose(
            batched_out.cameras[name].cost_image, single_out.cameras[name].cost_image, atol=1e-5
        )
    np.testing.assert_allclose(batched_out.cost, single_out.cost, atol=1e-5)


def test_rig_specs_of_a_rig_log(tmp_path: Path) -> None:
    from tests.runtime._rig_logs import write_rig_log
    from vstrong.logs import Rig
    from vstrong.runtime.rig import rig_specs

    path = write_rig_log(tmp_path / "rig")
    specs, logs = rig_specs(Rig.open(path))
    assert [s.name for s in specs] == ["front", "rear"] and set(logs) == {"front", "rear"}
    assert specs[0].ego_mask is not None and specs[1].ego_mask is None
    specs, _ = rig_specs(Rig.open(path, ["rear"]))
    assert [s.name for s in specs] == ["rear"]
