"""What the importers (:mod:`~vstrong.logs.rosbag`, :mod:`~vstrong.logs.rellis3d`,
:mod:`~vstrong.logs.folder`) share: each scans its source, synchronises the images with the
poses (and depth / scans / clouds), counting the images it drops and why, then writes the
kept frames through a :class:`~vstrong.logs.writer.LogWriter` with a progress bar and
prints a one-line summary.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vstrong.logs.format import LogMeta
from vstrong.logs.writer import LogWriter
from vstrong.utils.errors import ConfigError
from vstrong.utils.progress import ProgressBar, progress

T = TypeVar("T")

#: How many frames, spread over a log, an importer reads scans of for a ground fit.
GROUND_FIT_FRAMES = 20


@dataclass
class DropCounts:
    """Images dropped while synchronising, per reason (in the order the reasons were
    declared, which is the order the messages list them)."""

    counts: dict[str, int]

    @classmethod
    def of(cls, *reasons: str) -> DropCounts:
        """Counters at zero for ``reasons``."""
        return cls(dict.fromkeys(reasons, 0))

    def drop(self, reason: str) -> None:
        """Count one image dropped for ``reason`` (one of the declared reasons)."""
        self.counts[reason] += 1

    @property
    def total(self) -> int:
        """Images dropped for any reason."""
        return sum(self.counts.values())

    def detail(self) -> str:
        """``"4 outside the pose times, 1 no depth within tolerance"`` (non-zero reasons)."""
        return ", ".join(f"{v} {k}" for k, v in self.counts.items() if v)

    def warn(
        self,
        what: str,
        n_images: int,
        category: type[Warning],
        context: str = "",
        stacklevel: int = 2,
    ) -> None:
        """Warn ``"WHAT: dropped N of M images (DETAIL)CONTEXT"`` when any image was dropped.

        ``stacklevel`` counts from the caller, as for :func:`warnings.warn`.
        """
        if self.total:
            warnings.warn(
                f"{what}: dropped {self.total} of {n_images} images ({self.detail()}){context}",
                category,
                stacklevel=stacklevel + 1,
            )


def time_spans(**named: ArrayLike) -> str:
    """``"images 1.000..2.000 s, poses 0.500..3.000 s"``: each non-empty series' range, in
    argument order (a message that says why times did not match)."""
    parts = []
    for name, times in named.items():
        t = np.asarray(times, dtype=np.float64)
        if t.size:
            parts.append(f"{name} {t.min():.3f}..{t.max():.3f} s")
    return ", ".join(parts)


def nearest_within(times: NDArray[np.float64], t: float, tolerance: float) -> int | None:
    """Index of the sample of ``times`` (N,) nearest to ``t``, or None when there is none
    within ``tolerance`` seconds (or no sample at all)."""
    if not times.size:
        return None
    k = int(np.argmin(np.abs(times - t)))
    return k if abs(times[k] - t) <= tolerance else None


def first_frames(kept: list[T], max_frames: int | None) -> list[T]:
    """The first ``max_frames`` kept frames (all of them when None)."""
    return kept if max_frames is None else kept[:max_frames]


def spread_indices(n: int, count: int = GROUND_FIT_FRAMES) -> NDArray[np.int64]:
    """(min(n, count),) positions spread evenly over ``0..n-1`` (first and last included;
    may repeat a position when n is small)."""
    return np.linspace(0, n - 1, min(n, count)).astype(int)


# What each numeric field an importer config may have must be (a field an importer lacks
# is not checked): "positive" > 0, "non-negative" >= 0, "finite" any finite number.
_NUMBER_RULES = {
    "sync_tolerance": "non-negative",
    "max_pose_gap": "positive",
    "fill_radius_px": "non-negative",
    "min_range": "non-negative",
    "max_range": "positive",
    "resample_hz": "positive",
    "pose_rate_hz": "positive",
    "depth_scale_16u": "positive",
    "lidar_height": "positive",
    "base_height": "finite",
    "camera_height": "finite",
    "pose_start": "finite",
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def check_import_config(config: object) -> None:
    """Refuse an importer config's impossible numbers before any input is read: a ``resize``
    that is not two positive integers, a NaN or negative tolerance, rate or height, a
    ``max_frames`` below 1, an empty ``ground_range``. Raises :class:`ConfigError` naming
    the flag (``--resize``, ``--base-height``).

    Checked up front because the importers would otherwise fail late, with a traceback
    from the camera model or the log writer (a 0x0 camera, a NaN pose), or not at all.
    """
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}  # type: ignore[arg-type]
    resize = values.get("resize")
    if resize is not None:
        ok = (
            isinstance(resize, tuple | list)
            and len(resize) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in resize)
        )
        if not ok:
            shown = " ".join(map(str, resize)) if isinstance(resize, tuple | list) else resize
            raise ConfigError(
                f"--resize {shown}: WIDTH HEIGHT must be two positive integers (pixels)"
            )
    max_frames = values.get("max_frames")
    if max_frames is not None and not (
        isinstance(max_frames, int) and not isinstance(max_frames, bool) and max_frames >= 1
    ):
        raise ConfigError(f"--max-frames must be a positive integer, got {max_frames!r}")
    for name, rule in _NUMBER_RULES.items():
        v = values.get(name)
        if v is None:
            continue
        ok = _is_number(v) and math.isfinite(v)
        if ok and rule == "positive":
            ok = v > 0
        elif ok and rule == "non-negative":
            ok = v >= 0
        if not ok:
            what = {"finite": "a finite number"}.get(rule, f"a {rule} finite number")
            raise ConfigError(f"{_flag(name)} must be {what}, got {v!r}")
    lo_hi = [("min_range", "max_range")] if "min_range" in values else []
    for lo, hi in lo_hi:
        if not values[lo] < values[hi]:
            raise ConfigError(
                f"{_flag(lo)} ({values[lo]!r}) must be below {_flag(hi)} ({values[hi]!r})"
            )
    band = values.get("ground_range")
    if band is not None:
        ok = (
            len(band) == 2
            and all(_is_number(v) and math.isfinite(v) for v in band)
            and 0 <= band[0] < band[1]
        )
        if not ok:
            raise ConfigError(
                f"--ground-range {' '.join(map(str, band))}: MIN MAX must be finite "
                "distances with 0 <= MIN < MAX (metres)"
            )


class ImportWriter:
    """A :class:`LogWriter` with an importer's progress bar over the frames it writes.

    Use as a context manager: ``add_frame`` each kept frame in time order, ``set_poses``,
    write any extra file into ``folder``; the log is published when the block ends without
    an error. Then :meth:`report` prints the importer's summary line (when progress is on).

    Args:
        out: output log folder.
        meta: the log's metadata.
        total: frames that will be written (the progress bar's length).
        desc: what is imported, e.g. ``"rosbag drive.bag"``; starts the progress and the
            summary lines.
        overwrite / image_format: passed to :class:`LogWriter`.
        show_progress: show the progress bar and the summary.
    """

    def __init__(
        self,
        out: Path,
        meta: LogMeta,
        *,
        total: int,
        desc: str,
        overwrite: bool,
        image_format: str,
        show_progress: bool,
    ) -> None:
        self.out = out
        self.desc = desc
        self.frames = 0
        self.poses = 0
        self._show = show_progress
        self._bar: ProgressBar[Any] = progress(
            total=total, desc=desc, unit="frame", enabled=show_progress
        )
        self._writer = LogWriter(out, meta, overwrite=overwrite, image_format=image_format)

    @classmethod
    def of(
        cls, config: Any, out: Path, meta: LogMeta, *, total: int, desc: str, progress: bool
    ) -> ImportWriter:
        """The writer of an importer ``config`` (its ``overwrite`` and ``image_format``)."""
        return cls(
            out,
            meta,
            total=total,
            desc=desc,
            overwrite=config.overwrite,
            image_format=config.image_format,
            show_progress=progress,
        )

    def __enter__(self) -> ImportWriter:
        self._writer.__enter__()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._bar.close()
        self._writer.__exit__(exc_type, exc, tb)

    @property
    def folder(self) -> Path:
        """The writer's temporary log folder (extra files go here)."""
        return self._writer.folder

    def add_frame(self, timestamp: float, *frame_data: Any, camera: str | None = None) -> None:
        """Write the next frame of ``camera`` (arguments as :meth:`LogWriter.add_frame`; the
        camera is needed for a rig of several) and advance the progress bar."""
        self._writer.add_frame(timestamp, *frame_data, camera=camera)
        self.frames += 1
        self._bar.update(1)

    def set_poses(self, timestamps: Sequence[float] | NDArray[np.float64], T: ArrayLike) -> None:
        """The pose table: (N,) stamps and (N, 4, 4) ``T_world_vehicle``."""
        self._writer.set_poses(timestamps, T)
        self.poses = len(timestamps)

    def set_ego_mask(self, mask: ArrayLike, camera: str | None = None) -> None:
        """(H, W) bool, True on the own vehicle's pixels seen by ``camera``."""
        self._writer.set_ego_mask(mask, camera=camera)

    def report(self, dropped: int, details: str) -> None:
        """Print ``"DESC: wrote N frames, P poses to OUT (dropped D; DETAILS)"`` on stderr
        when progress is on."""
        if self._show:
            print(
                f"{self.desc}: wrote {self.frames} frames, {self.poses} poses to {self.out} "
                f"(dropped {dropped}; {details})",
                file=sys.stderr,
            )
