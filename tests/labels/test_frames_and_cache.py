"""Per-frame labels, samples and the cache."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml

from vstrong.labels import (
    FrameLabels,
    HorizonError,
    LabelConfig,
    SamplingConfig,
    SkipFrame,
    allowed_pixels,
    compute_frame_labels,
    create_proposer,
    ensure_labels,
    sample_inside_outside,
    sample_pixels,
)
from vstrong.labels.cache import data_key
from vstrong.labels.config import FootprintConfig, ProposerConfig

NONE = LabelConfig(proposer=ProposerConfig(name="none"))


def _at(mask, uv):
    return mask[uv[:, 1].astype(int), uv[:, 0].astype(int)]


def test_samples_respect_masks_ego_and_unknown_depth(flat_log):
    cfg = LabelConfig()
    fl = compute_frame_labels(flat_log, 0, cfg, create_proposer(cfg.proposer))
    depth = flat_log.load_depth(0)
    ego = flat_log.ego_mask
    assert ego.any()
    assert len(fl.traj_pos) == 256 and len(fl.traj_neg) == 1024
    assert len(fl.mask_pos) == 512 and len(fl.mask_neg) == 1024
    assert np.all(np.mod(fl.traj_pos, 1) == 0)  # pixel centres
    assert _at(fl.traj_mask, fl.traj_pos).all() and not _at(fl.traj_mask, fl.traj_neg).any()
    assert fl.mask is not None
    assert _at(fl.mask, fl.mask_pos).all()
    assert not (_at(fl.mask, fl.mask_neg) | _at(fl.traj_mask, fl.mask_neg)).any()
    for pts in (fl.traj_pos, fl.traj_neg, fl.mask_pos, fl.mask_neg):
        assert not _at(ego, pts).any()
        assert np.isfinite(_at(depth, pts)).all()  # never on unknown depth (the sky)
    assert not (fl.traj_mask & ego).any() and not (fl.mask & ego).any()


def test_sampling_is_seeded_and_order_independent(flat_log):
    a = compute_frame_labels(flat_log, 1, NONE, None)
    b = compute_frame_labels(flat_log, 1, NONE, None)
    np.testing.assert_array_equal(a.traj_pos, b.traj_pos)
    other = dataclasses.replace(NONE, sampling=SamplingConfig(seed=5))
    c = compute_frame_labels(flat_log, 1, other, None)
    assert not np.array_equal(a.traj_pos, c.traj_pos)


def test_sample_pixels_small_regions_and_reference():
    rng = np.random.default_rng(0)
    region = np.zeros((8, 10), dtype=bool)
    assert sample_pixels(region, 5, rng).shape == (0, 2)
    region[2, 3] = region[5, 7] = True
    pts = sample_pixels(region, 6, rng)  # fewer pixels than samples: with replacement
    assert pts.shape == (6, 2) and set(map(tuple, pts.tolist())) <= {(3.0, 2.0), (7.0, 5.0)}
    big = rng.random((30, 40)) < 0.5
    pts = sample_pixels(big, 100, rng)
    assert len(np.unique(pts, axis=0)) == 100  # without replacement when possible
    # Reference: the same draw done pixel by pixel.
    flat = [r * 40 + c for r in range(30) for c in range(40) if big[r, c]]
    pick = np.random.default_rng(1).choice(np.array(flat), size=10, replace=False)
    ref = np.array([[p % 40, p // 40] for p in pick], dtype=np.float32)
    np.testing.assert_array_equal(sample_pixels(big, 10, np.random.default_rng(1)), ref)
    allowed = np.ones_like(big)
    allowed[:, :20] = False
    pos, neg = sample_inside_outside(big, allowed, 50, 50, rng)
    assert (pos[:, 0] >= 20).all() and (neg[:, 0] >= 20).all()


def test_allowed_pixels_rule():
    depth = np.array([[1.0, np.nan], [0.0, 2.0]], np.float32)
    ego = np.array([[False, False], [False, True]])
    np.testing.assert_array_equal(allowed_pixels(ego, depth, True), [[True, False], [False, False]])
    np.testing.assert_array_equal(allowed_pixels(ego, depth, False), [[True, True], [True, False]])


def test_frames_without_labels_are_skipped_with_a_reason(flat_log, tmp_path):
    few = dataclasses.replace(NONE, sampling=SamplingConfig(min_positive_pixels=10**6))
    with pytest.raises(SkipFrame) as e:
        compute_frame_labels(flat_log, 0, few, None)
    assert e.value.reason == "few_positives" and "trace points" in e.value.detail
    ls = ensure_labels(flat_log, few, cache_dir=tmp_path, progress=False)
    assert len(ls) == 0 and ls.skip_counts == {"few_positives": 3}
    assert ls.get(0) is None and ls.skipped[0].reason == "few_positives"
    summary = json.loads((ls.folder / "summary.json").read_text())
    assert summary["skip_reasons"] == {"few_positives": 3}


def test_last_frame_has_short_horizon(tmp_path):
    from labels_scenes import Scene, straight_poses, write_log

    from vstrong.logs import Log

    t, T = straight_poses(30)
    log = Log.open(write_log(tmp_path / "l", Scene(), t, T, [0.0, float(t[-1])]))
    ls = ensure_labels(log, NONE, cache_dir=tmp_path / "c", progress=False)
    assert ls.labelled == [0] and ls.skipped[1].reason == "short_horizon"


def test_pose_gap_at_frame_is_reported(tmp_path):
    from labels_scenes import Scene, straight_poses, write_log

    from vstrong.logs import Log

    t, T = straight_poses(60)
    keep = (t < 2.0) | (t > 3.6)
    log = Log.open(write_log(tmp_path / "l", Scene(), t[keep], T[keep], [0.0, 2.5]))
    with pytest.raises(HorizonError, match=r"frame 1 .*gap"):
        compute_frame_labels(log, 1, NONE, None)
    ls = ensure_labels(log, NONE, cache_dir=tmp_path / "c", progress=False)
    assert ls.skipped[1].reason == "pose_missing" and "gap" in ls.skipped[1].detail
    with pytest.raises(HorizonError):
        ensure_labels(log, NONE, cache_dir=tmp_path / "c2", progress=False, strict=True)


def test_frame_labels_round_trip(flat_log, tmp_path):
    cfg = LabelConfig()
    fl = compute_frame_labels(flat_log, 0, cfg, create_proposer(cfg.proposer))
    back = FrameLabels.load(fl.save(tmp_path / "f.npz"))
    for name in (
        "traj_mask",
        "mask",
        "traj_pos",
        "traj_neg",
        "mask_pos",
        "mask_neg",
        "trace_uv",
        "trace_state",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(fl, name))
    assert back.mask_score == pytest.approx(fl.mask_score) and back.counts == fl.counts
    nomask = compute_frame_labels(flat_log, 0, NONE, None)
    back = FrameLabels.load(nomask.save(tmp_path / "g.npz"))
    assert back.mask is None and back.mask_reason == "proposer_none"
    assert back.mask_pos.shape == (0, 2)
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a readable label file"):
        FrameLabels.load(tmp_path / "bad.npz")


def test_cache_reuses_resumes_and_subsets(flat_log, tmp_path):
    full = ensure_labels(flat_log, NONE, cache_dir=tmp_path, progress=False)
    assert full.computed == 3 and full.labelled == [0, 1, 2]
    again = ensure_labels(flat_log, NONE, cache_dir=tmp_path, progress=False)
    assert again.computed == 0
    full.path(1).unlink()  # as if interrupted before frame 1 was written
    resumed = ensure_labels(flat_log, NONE, cache_dir=tmp_path, progress=False)
    assert resumed.computed == 1
    # A shard computed alone equals the same frame of the full run.
    shard = ensure_labels(flat_log, NONE, cache_dir=tmp_path / "s", frames=[2], progress=False)
    assert shard.labelled == [2]
    np.testing.assert_array_equal(shard[2].traj_neg, full[2].traj_neg)
    with pytest.raises(KeyError):
        shard.get(0)
    # The mapping view and the ``indices`` spelling used by the trainer.
    same = ensure_labels(flat_log, NONE, cache_dir=tmp_path / "s", indices=[2], progress=False)
    assert same.computed == 0 and list(same.labels) == [2] and same.labels.get(0) is None
    np.testing.assert_array_equal(same.labels[2].traj_pos, shard[2].traj_pos)
    with pytest.raises(ValueError, match="not both"):
        ensure_labels(flat_log, NONE, cache_dir=tmp_path, frames=[0], indices=[0])
    stored = yaml.safe_load((full.folder / "config.yaml").read_text())
    assert LabelConfig.from_dict(stored) == NONE
    with pytest.raises(IndexError):
        ensure_labels(flat_log, NONE, cache_dir=tmp_path, frames=[7], progress=False)


def test_default_cache_lives_in_the_log(flat_log):
    ls = ensure_labels(flat_log, NONE, frames=[0], progress=False)
    key = f"{NONE.cache_key()}-{data_key(flat_log, NONE)}"
    assert ls.folder == flat_log.root / "cache" / "labels" / key


def test_config_is_yaml_serialisable_and_key_is_stable():
    cfg = LabelConfig()
    doc = yaml.safe_load(yaml.safe_dump(dataclasses.asdict(cfg)))
    assert LabelConfig.from_dict(doc) == cfg
    assert cfg.cache_key() == LabelConfig().cache_key()
    assert cfg.cache_key().startswith("classical-")
    changed = dataclasses.replace(cfg, footprint=FootprintConfig(horizon=100))
    assert changed.cache_key() != cfg.cache_key()
    dev = dataclasses.replace(cfg, proposer=ProposerConfig(sam_device="cuda"))
    assert dev.cache_key() == cfg.cache_key()
    assert (
        cfg.footprint.horizon,
        cfg.sampling.traj_positives,
        cfg.sampling.traj_negatives,
        cfg.sampling.mask_positives,
        cfg.sampling.mask_negatives,
    ) == (300, 256, 1024, 512, 1024)
    with pytest.raises(ValueError, match="unknown"):
        LabelConfig.from_dict({"footprint": {"horizn": 3}})


# ---------------------------------------------------------------- what the cache is keyed on
def _edit(path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, (old, text)
    path.write_text(text.replace(old, new, 1))


def _traj_area(labels) -> int:
    return int(sum(fl.traj_mask.sum() for fl in labels))


@pytest.fixture
def own_flat_log(tmp_path):
    """A writable copy of the flat drive (camera 1.5 m up, track 1.6 m): tests edit it."""
    from labels_scenes import Scene, straight_poses, write_log

    t, T = straight_poses(420)
    return write_log(tmp_path / "log", Scene(ego_rows=6), t, T, [0.0, 1.0, 2.0])


@pytest.mark.parametrize(
    ("old", "new"),
    [
        ("- [0.0, -1.0, 0.0, 1.5]", "- [0.0, -1.0, 0.0, 0.6]"),  # camera height 1.5 -> 0.6 m
        ("track_width: 1.6", "track_width: 0.4"),
    ],
    ids=["camera height", "track width"],
)
def test_editing_log_yaml_recomputes_the_labels(own_flat_log, tmp_path, old, new):
    from vstrong.logs import Log

    cache = tmp_path / "cache"
    before = ensure_labels(Log.open(own_flat_log), NONE, cache_dir=cache, progress=False)
    assert before.computed == 3
    area = _traj_area(before)
    _edit(own_flat_log / "log.yaml", old, new)
    log = Log.open(own_flat_log)
    after = ensure_labels(log, NONE, cache_dir=cache, progress=False)
    assert after.computed == 3 and after.folder != before.folder
    assert _traj_area(after) != area
    # The new labels are those of the edited log, as computed from scratch.
    fresh = ensure_labels(log, NONE, cache_dir=tmp_path / "fresh", progress=False)
    for i in fresh.labelled:
        np.testing.assert_array_equal(after[i].traj_mask, fresh[i].traj_mask)
    # Unchanged log: reused.
    assert ensure_labels(log, NONE, cache_dir=cache, progress=False).computed == 0


def test_edited_frame_files_and_tables_recompute_only_what_they_feed(own_flat_log, tmp_path):
    import os

    from vstrong.logs import Log

    def computed() -> int:
        log = Log.open(own_flat_log)
        return ensure_labels(log, NONE, cache_dir=tmp_path / "cache", progress=False).computed

    assert computed() == 3
    # An image the `none` proposer never reads: reused.
    img = own_flat_log / "images" / "000001.png"
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert computed() == 0
    # A rewritten depth map: recomputed.
    depth = own_flat_log / "depth" / "000001.npy"
    depth.write_bytes(depth.read_bytes())
    os.utime(depth, ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    assert computed() == 3
    # The pose table: recomputed.
    _edit(own_flat_log / "poses.csv", "\n", "\n\n")
    assert computed() == 3


def test_logs_sharing_a_cache_dir_do_not_share_labels(flat_log, box_log, tmp_path):
    ensure_labels(flat_log, NONE, cache_dir=tmp_path, progress=False)
    box = ensure_labels(box_log, NONE, cache_dir=tmp_path, progress=False)
    assert box.computed == 1  # not frame 0 of the flat drive
    expected = compute_frame_labels(box_log, 0, NONE, None).traj_mask
    np.testing.assert_array_equal(box[0].traj_mask, expected)


def test_bad_cache_dir_and_frames_are_one_line_user_errors(flat_log, tmp_path):
    from vstrong.labels import CacheDirError, FrameIndexError
    from vstrong.utils.errors import UserError

    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    for bad in (afile, afile / "below"):
        with pytest.raises(CacheDirError, match=r"--cache-dir") as e:
            ensure_labels(flat_log, NONE, cache_dir=bad, progress=False)
        assert str(afile) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(FrameIndexError, match=r"\[7\] out of range .* 3 frames") as e:
        ensure_labels(flat_log, NONE, cache_dir=tmp_path / "c", frames=[7], progress=False)
    assert isinstance(e.value, UserError) and isinstance(e.value, IndexError)


def test_stored_config_is_read_strictly(flat_log, tmp_path):
    from vstrong.labels import load_config
    from vstrong.utils.errors import ConfigError

    ls = ensure_labels(flat_log, NONE, cache_dir=tmp_path, frames=[0], progress=False)
    assert load_config(ls.folder) == NONE
    _edit(ls.folder / "config.yaml", "exclude_unknown_depth: true", "exclude_unknown_depth: 'no'")
    with pytest.raises(
        ConfigError,
        match=r"config\.yaml: sampling\.exclude_unknown_depth: expected true or false, got 'no'",
    ):
        load_config(ls.folder)
