"""``vstrong replay`` with a model that predicts an uncertainty: the second OccupancyGrid
topic /vstrong/uncertainty (count, stamps, grid metadata and values, read back with the
independent MCAP reader), the costmap policy, and no such topic for a model without."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (the 'ros' extra) is not installed")
pytest.importorskip("mcap.reader", reason="mcap is not installed")
pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is not installed")

from tests.cli.bad_input import assert_one_line_error, run_vstrong
from tests.runtime import _bags
from tests.runtime._helpers import ScriptedPredictor
from tests.runtime._memory import UncertainPredictor, save_checkpoint_with_memory
from tests.runtime.test_replay import read_bag
from vstrong.cli.main import main
from vstrong.costmap import CostmapConfig
from vstrong.runtime import Runtime, RuntimeConfig
from vstrong.runtime.replay import (
    UNCERTAINTY_TOPIC,
    BagTopics,
    merged_events,
    open_source,
    replay,
    run_loop,
)

TOPICS = BagTopics(_bags.IMAGE, _bags.INFO, f"odom:{_bags.ODOM}")
BAG_FLAGS = [
    "--image-topic", _bags.IMAGE, "--camera-info-topic", _bags.INFO,
    "--pose-source", f"odom:{_bags.ODOM}",
]  # fmt: skip


def _cost(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return np.tile(np.linspace(0.05, 0.45, w, dtype=np.float32), (h, 1))


def _unc(img: np.ndarray) -> np.ndarray:
    """Rising down the image (the near ground is the most unfamiliar), NaN in the first
    column."""
    h, w = img.shape[:2]
    u = np.tile(np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None], (1, w))
    u[:, 0] = np.nan
    return u


def _config(policy: str = "ignore") -> RuntimeConfig:
    cm = CostmapConfig(extent_x=12.0, extent_y=12.0, resolution=0.5, uncertainty_policy=policy)
    return RuntimeConfig(costmap=cm)


def _library(src_path: Path, predictor: object, config: RuntimeConfig) -> list:
    """The same drive through the runtime and replay's loop alone (no bag)."""
    src = open_source(src_path, TOPICS, need_extrinsics=True)
    outs: list = []
    rt = Runtime(predictor, src.T_base_camera, config)
    run_loop(rt, merged_events(src, config.max_pose_gap_s), on_output=outs.append)
    src.close()
    return outs


def _stamp_ns(msg: object) -> int:
    st = msg.header.stamp  # type: ignore[attr-defined]
    return st.sec * 10**9 + st.nanosec


def _info(msg: object) -> tuple:
    """A decoded OccupancyGrid's metadata: load time, resolution, size, origin pose."""
    i = msg.info  # type: ignore[attr-defined]
    p, q = i.origin.position, i.origin.orientation
    load = i.map_load_time.sec * 10**9 + i.map_load_time.nanosec
    return (load, i.resolution, i.width, i.height, p.x, p.y, p.z, q.x, q.y, q.z, q.w)


def test_replay_writes_the_uncertainty_grid_beside_the_costmap(tmp_path) -> None:
    src_path = _bags.write_bag(tmp_path / "in", "ros2-mcap")
    cfg = _config("unknown")
    pred = UncertainPredictor(_cost, _unc)
    src = open_source(src_path, TOPICS, need_extrinsics=True)
    summary = replay(src, pred, tmp_path / "out", config=cfg, show_progress=False)
    bag = read_bag(tmp_path / "out")
    outs = _library(src_path, pred, cfg)
    grids, uncs = bag["/vstrong/costmap"], bag[UNCERTAINTY_TOPIC]
    ns = [round(t * 1e9) for t in _bags.IMAGE_T]
    assert len(uncs) == len(grids) == len(outs) == len(ns)
    assert summary.counts["uncertainty"] == summary.counts["costmap"] == len(ns)
    assert [t for t, _ in uncs] == [t for t, _ in grids] == ns
    for (_, g), (_, u), out, t in zip(grids, uncs, outs, ns, strict=True):
        # The costmap's very grid: frame, stamp, load time, size, resolution, origin.
        assert u.header.frame_id == g.header.frame_id == "odom"
        assert _stamp_ns(u) == _stamp_ns(g) == t
        assert _info(u) == _info(g)
        data = np.asarray(u.data, dtype=np.int8)
        np.testing.assert_array_equal(data, out.uncertainty_occupancy)
        np.testing.assert_array_equal(np.asarray(g.data, dtype=np.int8), out.occupancy)
        assert data.min() >= -1 and data.max() <= 100 and len(set(data[data >= 0])) > 5
    # The policy acted: the cells whose fused uncertainty reached 0.5 are unknown in the
    # costmap, and only those changed from the "ignore" costmap.
    ignore = _library(src_path, pred, _config("ignore"))
    n_changed = 0
    for out, ref in zip(outs, ignore, strict=True):
        np.testing.assert_array_equal(out.uncertainty_occupancy, ref.uncertainty_occupancy)
        high = ref.uncertainty.reshape(-1) >= 0.5  # NaN (unknown) is never high
        changed = out.occupancy != ref.occupancy
        np.testing.assert_array_equal(changed, high & (ref.occupancy != -1))
        assert (out.occupancy[high] == -1).all()
        n_changed += int(changed.sum())
    assert n_changed > 0
    marker = json.loads((tmp_path / "out" / "vstrong_replay.json").read_text())
    assert (marker["uncertainty_policy"], marker["uncertainty_threshold"]) == ("unknown", 0.5)


def test_replay_of_a_model_without_uncertainty_writes_no_uncertainty_topic(tmp_path) -> None:
    src_path = _bags.write_bag(tmp_path / "in", "ros2-mcap")
    src = open_source(src_path, TOPICS, need_extrinsics=True)
    cfg = _config("lethal")  # a policy without an uncertainty changes nothing
    summary = replay(src, ScriptedPredictor(_cost), tmp_path / "out", config=cfg)
    bag = read_bag(tmp_path / "out")
    assert UNCERTAINTY_TOPIC not in bag and "uncertainty" not in summary.counts
    ref = _library(src_path, ScriptedPredictor(_cost), _config("ignore"))
    got = [np.asarray(g.data, dtype=np.int8) for _, g in bag["/vstrong/costmap"]]
    assert len(got) == len(ref) == len(_bags.IMAGE_T)
    for data, out in zip(got, ref, strict=True):
        np.testing.assert_array_equal(data, out.occupancy)


@pytest.mark.slow
def test_cli_replay_of_a_model_with_a_feature_memory(tmp_path) -> None:
    run = save_checkpoint_with_memory(tmp_path / "run")
    src_path = _bags.write_bag(tmp_path / "in", "ros2-mcap")
    out = tmp_path / "out"
    args = ["replay", "--source", str(src_path), "--run", str(run), "--out", str(out)]
    flags = ["--extent", "12", "--resolution", "0.5", "--uncertainty-policy", "cost"]
    assert main([*args, "--quiet", *BAG_FLAGS, *flags]) == 0
    from vstrong.inference import Predictor

    cfg = _config("cost")
    outs = _library(src_path, Predictor.from_checkpoint(run), cfg)
    bag = read_bag(out)
    uncs = bag[UNCERTAINTY_TOPIC]
    assert len(uncs) == len(bag["/vstrong/costmap"]) == len(outs) == len(_bags.IMAGE_T)
    for (_, u), (_, g), o in zip(uncs, bag["/vstrong/costmap"], outs, strict=True):
        assert _info(u) == _info(g) and _stamp_ns(u) == _stamp_ns(g)
        data = np.asarray(u.data, dtype=np.int8)
        np.testing.assert_array_equal(data, o.uncertainty_occupancy)
        np.testing.assert_array_equal(np.asarray(g.data, dtype=np.int8), o.occupancy)
        assert (data >= 0).any()
    marker = json.loads((out / "vstrong_replay.json").read_text())
    assert marker["uncertainty_policy"] == "cost"


@pytest.mark.parametrize(
    ("flags", "names"),
    [
        (["--uncertainty-threshold", "0"], ["--uncertainty-threshold", "(0, 1]"]),
        (["--uncertainty-threshold", "1.5"], ["--uncertainty-threshold"]),
    ],
)
def test_cli_bad_uncertainty_flags_are_one_line(tmp_path, flags, names) -> None:
    src = _bags.write_bag(tmp_path / "in", "ros2-mcap")
    out = tmp_path / "out"
    r = run_vstrong(
        ["replay", "--source", src, "--run", tmp_path / "no-run", "--out", out, *BAG_FLAGS, *flags]
    )
    assert_one_line_error(r, *names)
    assert not out.exists()


def test_a_log_source_carries_the_log_ego_mask(tiny_forest_log) -> None:
    from vstrong.logs import Log
    from vstrong.runtime.replay import log_source

    mask = Log.open(tiny_forest_log).ego_mask
    assert mask.any()  # the simulator renders the hood and knows its pixels
    src = log_source(tiny_forest_log)
    assert src.ego_mask is not None and (src.ego_mask == mask).all()
