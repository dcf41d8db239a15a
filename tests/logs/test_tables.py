"""Frame and pose tables: timestamps in the wrong unit, byte-order marks, empty tables."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from vstrong.logs import Log, TableError, TimestampError
from vstrong.logs.tables import read_frames_csv, read_poses_csv

EPOCH = 1581624663.149


def rewrite_times(path: Path, column: int, func) -> None:
    lines = path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[column] = func(float(cells[column]))
        out.append(",".join(cells))
    path.write_text("\n".join(out) + "\n")


@pytest.mark.parametrize(
    ("scale", "unit"), [(1e9, "nanoseconds"), (1e6, "microseconds"), (1e3, "milliseconds")]
)
def test_frame_timestamps_not_in_seconds(small_log: Path, scale: float, unit: str) -> None:
    # Poses in the same unit, so only the unit check can catch it.
    rewrite_times(small_log / "frames.csv", 1, lambda t: str(round((EPOCH + t) * scale)))
    rewrite_times(small_log / "poses.csv", 0, lambda t: str(round((EPOCH + t) * scale)))
    with pytest.raises(TimestampError) as e:
        Log.open(small_log)
    msg = str(e.value)
    assert e.value.path.name == "frames.csv" and e.value.line == 2
    assert "column 2 (timestamp)" in msg and unit in msg and "seconds" in msg


def test_pose_timestamps_in_nanoseconds(small_log: Path) -> None:
    rewrite_times(small_log / "poses.csv", 0, lambda t: str(round((EPOCH + t) * 1e9)))
    with pytest.raises(TimestampError) as e:
        read_poses_csv(small_log / "poses.csv")
    assert e.value.line == 2 and "column 1 (timestamp)" in str(e.value)
    assert "nanoseconds" in str(e.value)


def test_epoch_seconds_are_fine(small_log: Path) -> None:
    rewrite_times(small_log / "frames.csv", 1, lambda t: repr(EPOCH + t))
    rewrite_times(small_log / "poses.csv", 0, lambda t: repr(EPOCH + t))
    log = Log.open(small_log)
    assert log.timestamps[0] == pytest.approx(EPOCH)


def test_byte_order_mark_is_accepted(small_log: Path) -> None:
    frames, poses = small_log / "frames.csv", small_log / "poses.csv"
    want_frames, want_poses = read_frames_csv(frames), read_poses_csv(poses)
    for path in (frames, poses):
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert read_frames_csv(frames) == want_frames
    t, T = read_poses_csv(poses)
    np.testing.assert_array_equal(t, want_poses[0])
    np.testing.assert_array_equal(T, want_poses[1])


@pytest.mark.parametrize("body", ["", "\n\n"])
def test_empty_pose_table_is_one_clean_error(small_log: Path, body: str) -> None:
    poses = small_log / "poses.csv"
    poses.write_text(poses.read_text().splitlines()[0] + "\n" + body)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(TableError, match="pose table has no poses"):
            read_poses_csv(poses)
