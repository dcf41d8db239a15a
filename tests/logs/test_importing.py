"""The importers' shared bookkeeping: drop counts and their message, the synchronisation
helpers and the writer with progress and summary line."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tests.support.logs import small_meta
from vstrong.logs import Log
from vstrong.logs.importing import (
    DropCounts,
    ImportWriter,
    first_frames,
    nearest_within,
    spread_indices,
    time_spans,
)


class _Dropped(UserWarning):
    pass


def test_drop_counts_message_lists_nonzero_reasons_in_declared_order() -> None:
    d = DropCounts.of("no pose", "no depth", "duplicate")
    for reason in ("duplicate", "no pose", "duplicate"):
        d.drop(reason)
    assert d.total == 3 and d.counts == {"no pose": 1, "no depth": 0, "duplicate": 2}
    assert d.detail() == "1 no pose, 2 duplicate"
    with pytest.warns(_Dropped) as caught:
        d.warn("drive.bag", 9, _Dropped, "; images 1.000..2.000 s", stacklevel=1)
    assert str(caught[0].message) == (
        "drive.bag: dropped 3 of 9 images (1 no pose, 2 duplicate); images 1.000..2.000 s"
    )
    # stacklevel counts from the caller of warn(), like warnings.warn: 1 is the caller.
    assert caught[0].filename == __file__
    with pytest.raises(KeyError):
        d.drop("misspelt reason")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DropCounts.of("a").warn("x", 1, _Dropped)  # nothing dropped: no warning


def test_synchronisation_helpers_known_answers() -> None:
    t = np.array([1.0, 2.0, 3.5])
    assert nearest_within(t, 2.04, 0.05) == 1
    assert nearest_within(t, 2.06, 0.05) is None
    assert nearest_within(t, 10.0, 100.0) == 2
    assert nearest_within(np.zeros(0), 1.0, 1.0) is None
    assert time_spans(images=[2.0, 1.0], poses=np.zeros(0), depth=[0.5]) == (
        "images 1.000..2.000 s, depth 0.500..0.500 s"
    )
    assert first_frames([1, 2, 3], None) == [1, 2, 3] and first_frames([1, 2, 3], 2) == [1, 2]
    assert spread_indices(100, 5).tolist() == [0, 24, 49, 74, 99]
    assert spread_indices(3, 20).tolist() == [0, 1, 2]


def test_import_writer_writes_the_log_and_reports(tmp_path, capsys) -> None:
    meta = small_meta()
    cam = meta.camera
    out = tmp_path / "log"
    with ImportWriter(
        out,
        meta,
        total=2,
        desc="test src",
        overwrite=False,
        image_format="png",
        show_progress=True,
    ) as w:
        for k in range(2):
            rgb = np.full((cam.height, cam.width, 3), 10 * k, np.uint8)
            w.add_frame(0.1 * k, rgb, np.full((cam.height, cam.width), 2.0, np.float32))
        w.set_poses(np.array([0.0, 0.1, 0.2]), np.tile(np.eye(4), (3, 1, 1)))
        assert not out.exists()  # published only when the block ends
    w.report(4, "more")
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == f"test src: wrote 2 frames, 3 poses to {out} (dropped 4; more)"
    assert err[0].startswith("test src: ")  # the progress lines come first
    log = Log.open(out)
    assert len(log) == 2 and log.load_image(1)[0, 0, 0] == 10
    # Quiet: neither progress nor summary.
    with ImportWriter(
        tmp_path / "quiet",
        meta,
        total=1,
        desc="q",
        overwrite=False,
        image_format="png",
        show_progress=False,
    ) as w:
        w.add_frame(
            0.0,
            np.zeros((cam.height, cam.width, 3), np.uint8),
            np.ones((cam.height, cam.width), np.float32),
        )
        w.set_poses(np.array([0.0, 0.1]), np.tile(np.eye(4), (2, 1, 1)))
    w.report(0, "x")
    assert capsys.readouterr().err == ""
