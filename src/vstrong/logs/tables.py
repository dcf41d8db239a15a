"""The frame table (``frames.csv``) and pose table (``poses.csv``).

Both are plain CSV with a header: small, diff-able, and readable by pandas, spreadsheets
and ``numpy.loadtxt``. Floats are written with 17 significant digits so they round-trip.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import make_se3, rigidity_error
from vstrong.logs.errors import (
    LogError,
    MissingFileError,
    PoseError,
    TableError,
    TimestampError,
)

FRAME_COLUMNS = ("index", "timestamp", "image", "depth", "label")
POSE_COLUMNS = (
    "timestamp",
    "r00",
    "r01",
    "r02",
    "tx",
    "r10",
    "r11",
    "r12",
    "ty",
    "r20",
    "r21",
    "r22",
    "tz",
)
# Rotations written by other tools (float32 SLAM output, say) are orthonormal to ~1e-6.
ROTATION_TOLERANCE = 1e-4
# Timestamps are seconds; 1e11 s is the year 5138. Larger values are Unix time in a finer
# unit (ROS and most loggers store nanoseconds), which would parse but break every time
# difference downstream.
MAX_SECONDS = 1e11
# utf-8-sig also reads files without a byte-order mark; spreadsheets (Excel's "CSV UTF-8")
# write one, and it would otherwise hide inside the first header cell.
TABLE_ENCODING = "utf-8-sig"


def read_text_file(path: Path, encoding: str = "utf-8", what: str = "file") -> str:
    """The text of ``path``; a :class:`LogError` naming the file, line and byte where it is
    not UTF-8 (a Latin-1 export, a binary file under a text name) or it cannot be read."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(path, f"{what} is missing") from None
    except IsADirectoryError:
        raise LogError(path, f"{what} is a folder, expected a text file") from None
    except OSError as e:
        raise LogError(path, f"cannot read: {e.strerror or e}") from None
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise LogError(
            path,
            f"not UTF-8 text: byte 0x{data[e.start]:02x} at byte offset {e.start} cannot be "
            f"decoded (save the {what} as UTF-8)",
            line,
        ) from None


@dataclass(frozen=True)
class FrameRecord:
    """One row of the frame table: where a frame's files are (relative to the log)."""

    index: int
    timestamp: float
    image: str
    depth: str
    label: str | None
    line: int
    """1-based line in frames.csv (header = line 1), for error messages."""


def _fmt(x: float) -> str:
    return format(float(x), ".17g")


def frames_to_csv(records: list[FrameRecord]) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(FRAME_COLUMNS)
    for r in records:
        w.writerow([r.index, _fmt(r.timestamp), r.image, r.depth, r.label or ""])
    return out.getvalue()


_UNITS = (("nanoseconds", 1e17, "1e9"), ("microseconds", 1e14, "1e6"), ("milliseconds", 0, "1e3"))


def _check_seconds(path: Path, text: str, t: float, line: int, column: int) -> None:
    """Raise TimestampError when ``t`` is too large to be seconds, naming the likely unit."""
    if not abs(t) >= MAX_SECONDS:
        return
    unit, divisor = next((u, d) for u, lo, d in _UNITS if abs(t) >= lo)
    raise TimestampError(
        path,
        f"column {column} (timestamp): {text.strip()} is too large for seconds; it looks "
        f"like {unit} (timestamps are in seconds: divide by {divisor})",
        line,
    )


def read_frames_csv(path: Path) -> list[FrameRecord]:
    """Parse frames.csv; checks the header, numbers, units and timestamp order."""
    if not path.is_file():
        raise MissingFileError(path, "frame table is missing")
    rows = list(csv.reader(io.StringIO(read_text_file(path, TABLE_ENCODING, "frame table"))))
    if not rows or tuple(c.strip() for c in rows[0]) != FRAME_COLUMNS:
        raise TableError(path, f"header must be {','.join(FRAME_COLUMNS)}", line=1)
    records: list[FrameRecord] = []
    seen: dict[int, int] = {}
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(FRAME_COLUMNS):
            raise TableError(path, f"expected {len(FRAME_COLUMNS)} columns, got {len(row)}", line)
        try:
            index = int(row[0])
        except ValueError:
            raise TableError(path, f"index {row[0]!r} is not an integer", line) from None
        try:
            timestamp = float(row[1])
        except ValueError:
            raise TableError(path, f"timestamp {row[1]!r} is not a number", line) from None
        if not np.isfinite(timestamp):
            raise TimestampError(path, f"timestamp {row[1]!r} is not finite", line)
        _check_seconds(path, row[1], timestamp, line, 2)
        if index in seen:
            raise TableError(path, f"index {index} already used on line {seen[index]}", line)
        seen[index] = line
        if records and timestamp <= records[-1].timestamp:
            kind = "duplicate" if timestamp == records[-1].timestamp else "decreasing"
            raise TimestampError(
                path,
                f"{kind} timestamp {timestamp:.9f} (line {records[-1].line} has "
                f"{records[-1].timestamp:.9f}); timestamps must strictly increase",
                line,
            )
        if not row[2].strip() or not row[3].strip():
            raise TableError(path, "image and depth paths are required", line)
        records.append(
            FrameRecord(
                index, timestamp, row[2].strip(), row[3].strip(), row[4].strip() or None, line
            )
        )
    if not records:
        raise TableError(path, "frame table has no frames")
    return records


def poses_to_csv(timestamps: NDArray[np.float64], T: NDArray[np.float64]) -> str:
    out = io.StringIO()
    out.write(",".join(POSE_COLUMNS) + "\n")
    rows = T[:, :3, :4].reshape(-1, 12)
    for t, r in zip(timestamps, rows, strict=True):
        out.write(",".join([_fmt(t), *(_fmt(v) for v in r)]) + "\n")
    return out.getvalue()


def read_poses_csv(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Parse poses.csv into timestamps (N,) and T_world_vehicle (N, 4, 4), checked."""
    if not path.is_file():
        raise MissingFileError(path, "pose table is missing")
    text = read_text_file(path, TABLE_ENCODING, "pose table")
    # Universal newlines, as text-mode open() gave: a table saved on Windows parses too.
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    header, _, body = text.partition("\n")
    if tuple(c.strip() for c in header.strip().split(",")) != POSE_COLUMNS:
        raise TableError(path, f"header must be {','.join(POSE_COLUMNS)}", line=1)
    lines = body.splitlines()
    if not any(text.strip() for text in lines):
        # Checked before loadtxt, which would warn about the empty input on stderr.
        raise TableError(path, "pose table has no poses")
    try:
        data = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError:
        # Slow path only to name the offending line.
        for i, text in enumerate(lines, start=2):
            if not text.strip():
                continue
            parts = text.split(",")
            if len(parts) != len(POSE_COLUMNS):
                raise TableError(
                    path, f"expected {len(POSE_COLUMNS)} columns, got {len(parts)}", i
                ) from None
            try:
                [float(p) for p in parts]
            except ValueError:
                raise TableError(path, "a value is not a number", i) from None
        raise TableError(path, "does not parse as numbers") from None
    if data.shape[0] == 0:
        raise TableError(path, "pose table has no poses")
    if data.shape[1] != len(POSE_COLUMNS):
        raise TableError(path, f"expected {len(POSE_COLUMNS)} columns, got {data.shape[1]}", 2)
    # Map data rows back to file lines (blank lines are skipped by loadtxt).
    line_of = [i for i, text in enumerate(lines, start=2) if text.strip()]
    t = data[:, 0]
    bad = np.nonzero(~np.isfinite(data).all(axis=1))[0]
    if bad.size:
        raise PoseError(path, "pose has NaN or infinite values", line_of[bad[0]])
    big = np.nonzero(np.abs(t) >= MAX_SECONDS)[0]
    if big.size:
        i = int(big[0])
        _check_seconds(path, lines[line_of[i] - 2].split(",")[0], float(t[i]), line_of[i], 1)
    order = np.nonzero(np.diff(t) <= 0)[0]
    if order.size:
        i = order[0] + 1
        kind = "duplicate" if t[i] == t[i - 1] else "decreasing"
        raise TimestampError(
            path, f"{kind} pose timestamp {t[i]:.9f}; timestamps must strictly increase", line_of[i]
        )
    m = data[:, 1:].reshape(-1, 3, 4)
    T = make_se3(m[:, :, :3], m[:, :, 3])
    err = rigidity_error(T)
    bad = np.nonzero(err > ROTATION_TOLERANCE)[0]
    if bad.size:
        raise PoseError(
            path,
            f"rotation is not orthonormal (error {err[bad[0]]:.2e} > {ROTATION_TOLERANCE:g})",
            line_of[bad[0]],
        )
    return t, T
