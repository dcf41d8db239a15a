"""Online learning from several cameras: each camera's frames labelled with its own
extrinsics and ego mask (equal to a one-camera learner of that camera), one decoder, and
``vstrong replay --learn`` of a rig log feeding every camera."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from tests.runtime._rig_logs import write_rig_log
from vstrong.labels import FootprintConfig, LabelConfig, SkipFrame
from vstrong.logs import Rig
from vstrong.models.encoders import DEFAULT_ENCODER, create_encoder
from vstrong.models.model import ModelConfig, TraversabilityModel
from vstrong.runtime import PoseSample
from vstrong.runtime.online import OnlineConfig, OnlineLearner, StoredFrame
from vstrong.runtime.replay import camera_info_of

LABELS = LabelConfig(footprint=FootprintConfig(horizon=40))  # 2 s of the 20 Hz poses


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Rig:
    return Rig.open(write_rig_log(tmp_path_factory.mktemp("rig") / "log", tail_s=2.5))


def model() -> TraversabilityModel:
    torch.manual_seed(0)
    m = TraversabilityModel(
        ModelConfig(input_width=64, input_height=48), encoder=create_encoder(DEFAULT_ENCODER)
    )
    m.update_z(F.normalize(torch.randn(4, m.dim), dim=1))
    return m.eval()


def learner(geometry: dict | None, T: np.ndarray, mask: np.ndarray | None) -> OnlineLearner:
    cfg = OnlineConfig(mode="sync", label_stride=1, holdout_every=0, labels=LABELS)
    return OnlineLearner(model(), T, cfg, ego_mask=mask, cameras=geometry)


def labels_or_skip(lr: OnlineLearner, frame: StoredFrame) -> object:
    try:
        return lr.labels_for(frame)
    except SkipFrame as e:
        return f"skipped: {e.reason}"


def test_each_camera_is_labelled_with_its_own_geometry(rig: Rig) -> None:
    geometry = {
        n: (
            np.asarray(rig[n].meta.T_vehicle_camera),
            rig[n].ego_mask if rig[n].ego_mask.any() else None,
        )
        for n in rig.names
    }
    both = learner(geometry, geometry["front"][0], None)
    for t, T in zip(rig["front"].pose_times, rig["front"].poses, strict=True):
        both.add_pose(PoseSample(float(t), T))
    got = {}
    for n in rig.names:
        log = rig[n]
        frame = StoredFrame(
            1, float(log.records[1].timestamp), log.load_image(1), np.zeros(0, np.float32),
            camera_info_of(log.meta.camera, n), False, n,
        )  # fmt: skip
        frame.depth = both._flat_depth(frame.camera, n)
        alone = learner(None, *geometry[n])
        alone._times, alone._poses = both._times, both._poses
        own = labels_or_skip(alone, dataclasses.replace(frame, camera_name=None))
        got[n] = labels_or_skip(both, frame)
        if isinstance(own, str):
            assert got[n] == own
        else:
            for key in ("traj_pos", "traj_neg", "traj_mask"):
                np.testing.assert_array_equal(getattr(got[n], key), getattr(own, key))
    # driving forward, the front camera sees the footprint ahead; the rear one cannot
    assert not isinstance(got["front"], str) and len(got["front"].traj_pos) > 0
    rear = got["rear"]
    assert isinstance(rear, str) or len(rear.traj_pos) < len(got["front"].traj_pos)


def test_the_learner_refuses_a_frame_of_an_unknown_camera(rig: Rig) -> None:
    from vstrong.runtime import ImageFrame

    lr = learner({"front": (np.asarray(rig["front"].meta.T_vehicle_camera), None)}, np.eye(4), None)
    info = camera_info_of(rig["front"].meta.camera, "front")
    lr.add_frame(ImageFrame(1.0, rig["front"].load_image(0), info), camera="side")
    lr.add_frame(ImageFrame(1.1, rig["front"].load_image(1), info), camera="front")
    assert lr.stats.bad_frames == 1 and lr.stats.kept == 1


def test_replay_learn_of_a_rig_log_feeds_every_camera(rig: Rig, tmp_path: Path) -> None:
    pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")
    from tests.cli.bad_input import run_vstrong
    from tests.support.models import save_tiny_checkpoint

    run = save_tiny_checkpoint(tmp_path / "run", 64, 48)
    out, adapted = tmp_path / "bag", tmp_path / "adapted"
    args = ["replay", "--source", rig.root, "--run", run, "--out", out]
    res = run_vstrong([*args, "--learn", "--learn-sync", "--learn-out", adapted])
    assert res.returncode == 0, res.stderr
    n = sum(len(rig[c]) for c in rig.names)
    assert f"learning: {n} frames in" in res.stdout, res.stdout
    assert (adapted / "online_stats.json").is_file() and (out / "metadata.yaml").is_file()
