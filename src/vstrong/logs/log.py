"""Reading driving logs: validation on open, lazy typed frames, interpolated poses."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import interpolate_poses
from vstrong.logs.errors import (
    ImageSizeError,
    LogError,
    LogFormatError,
    MissingFileError,
    PathOutsideLogError,
    RigLogError,
    TimestampError,
)
from vstrong.logs.format import BevMap, LogMeta
from vstrong.logs.imageio import image_size, read_depth, read_label, read_mask, read_rgb
from vstrong.logs.tables import FrameRecord, read_frames_csv, read_poses_csv, read_text_file

META_FILE = "log.yaml"


@dataclass
class Frame:
    """One camera frame of a log, decoded."""

    index: int
    timestamp: float
    image: NDArray[np.uint8]
    """(H, W, 3) RGB."""
    depth: NDArray[np.float32]
    """(H, W) metres along the optical axis, NaN where unknown."""
    label: NDArray[np.integer] | None
    """(H, W) class ids, if the log has ground truth."""
    T_world_vehicle: NDArray[np.float64]
    T_world_camera: NDArray[np.float64]


@dataclass
class ValidationReport:
    """What ``vstrong logs check`` prints: the first error (if any) and a summary."""

    path: Path
    error: LogError | None = None
    warnings: list[str] = field(default_factory=list)
    summary: dict[str, object] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.error is None


def read_meta(root: Path) -> LogMeta:
    """Parse ``root/log.yaml``; raises :class:`MissingFileError` or :class:`LogFormatError`."""
    meta_path = root / META_FILE
    if not root.is_dir():
        raise MissingFileError(root, "log folder does not exist")
    if not meta_path.is_file():
        raise MissingFileError(meta_path, "not a vstrong log: log.yaml is missing")
    return LogMeta.from_yaml(read_text_file(meta_path, what="log.yaml"), meta_path)


def read_camera_frames(root: Path, meta: LogMeta) -> list[FrameRecord]:
    """The frame table of camera ``meta.camera_name``."""
    return read_frames_csv(_resolve_inside(root, meta.frames, root / META_FILE, None, "frames"))


def _resolve_inside(root: Path, rel: str, table: Path, line: int | None, what: str) -> Path:
    if os.path.isabs(rel):
        raise PathOutsideLogError(
            table, f"{what} path {rel!r} is absolute; paths are relative to the log folder", line
        )
    path = (root / rel).resolve()
    try:
        path.relative_to(root.resolve())
    except ValueError:
        raise PathOutsideLogError(
            table, f"{what} path {rel!r} points outside the log folder", line
        ) from None
    return path


class Log:
    """A driving log on disk. Opening validates it; frames are decoded on access.

    ``log[i]`` is the i-th frame (table order, 0-based position, not the ``index``
    column) as a :class:`Frame`; ``len(log)`` the number of frames.
    """

    def __init__(
        self,
        root: Path,
        meta: LogMeta,
        records: list[FrameRecord],
        pose_times: NDArray[np.float64],
        poses: NDArray[np.float64],
    ) -> None:
        self.root = root
        self.meta = meta
        self.records = records
        self.pose_times = pose_times
        self.poses = poses
        """(N, 4, 4) T_world_vehicle at ``pose_times``."""

    # -- opening -------------------------------------------------------------------
    @classmethod
    def open(
        cls, path: str | os.PathLike[str], check_files: bool = True, camera: str | None = None
    ) -> Log:
        """Open and validate a log folder; raises a :class:`LogError` naming the file and line.

        A rig log (several cameras) opens one camera at a time: ``camera`` names it, and
        without it a rig of more than one camera is refused (:class:`RigLogError`) rather
        than read as its first camera. :func:`vstrong.logs.open_rig` opens every camera.
        """
        root = Path(path)
        meta = read_meta(root)
        meta_path = root / META_FILE
        if camera is None:
            if len(meta.camera_names) > 1:
                raise RigLogError(
                    meta_path,
                    f"this log has {len(meta.camera_names)} cameras "
                    f"({', '.join(meta.camera_names)}); choose one (--camera NAME)",
                )
            camera = meta.camera_names[0]
        try:
            meta = meta.for_camera(camera)
        except KeyError as e:
            raise RigLogError(meta_path, str(e.args[0])) from None
        records = read_camera_frames(root, meta)  # the frame table is checked first
        poses_path = _resolve_inside(root, meta.poses, meta_path, None, "poses")
        pose_times, poses = read_poses_csv(poses_path)
        return cls.open_camera(root, meta, pose_times, poses, check_files, records)

    @classmethod
    def open_camera(
        cls,
        root: Path,
        meta: LogMeta,
        pose_times: NDArray[np.float64],
        poses: NDArray[np.float64],
        check_files: bool = True,
        records: list[FrameRecord] | None = None,
    ) -> Log:
        """Open the camera ``meta.camera_name`` of a log whose metadata and poses (and
        perhaps this camera's frame table) are read."""
        meta_path = root / META_FILE
        frames_path = _resolve_inside(root, meta.frames, meta_path, None, "frames")
        if records is None:
            records = read_frames_csv(frames_path)
        log = cls(root, meta, records, pose_times, poses)
        log._check_pose_coverage(frames_path, root / meta.poses)
        if check_files:
            log._check_files(frames_path, meta_path)
        return log

    @property
    def camera_name(self) -> str:
        """This camera's name in its rig (:data:`SINGLE_CAMERA_NAME` for one-camera logs)."""
        return self.meta.camera_name

    def _check_pose_coverage(self, frames_path: Path, poses_path: Path) -> None:
        t0, t1 = self.pose_times[0], self.pose_times[-1]
        for r in self.records:
            if not t0 <= r.timestamp <= t1:
                raise TimestampError(
                    frames_path,
                    f"frame timestamp {r.timestamp:.9f} is outside the pose table's range "
                    f"[{t0:.9f}, {t1:.9f}] ({poses_path.name})",
                    r.line,
                )

    def _check_files(self, frames_path: Path, meta_path: Path) -> None:
        want = self.meta.camera.size
        checks: list[tuple[str, int | None, str, Path]] = []
        for r in self.records:
            for what, rel in (("image", r.image), ("depth", r.depth), ("label", r.label)):
                if rel is not None:
                    checks.append((what, r.line, rel, frames_path))
        if self.meta.ego_mask is not None:
            checks.append(("ego_mask", None, self.meta.ego_mask, meta_path))
        for what, line, rel, table in checks:
            p = _resolve_inside(self.root, rel, table, line, what)
            if not p.is_file():
                raise MissingFileError(table, f"{what} file {rel!r} does not exist", line)
            try:
                size = image_size(p)
            except LogError as e:
                raise type(e)(table, f"{what} {rel!r}: {e.detail}", line) from e
            if size != want:
                raise ImageSizeError(
                    table,
                    f"{what} {rel!r} is {size[0]}x{size[1]} but the camera is {want[0]}x{want[1]}",
                    line,
                )
        if self.meta.bev_map is not None:
            p = _resolve_inside(self.root, self.meta.bev_map, meta_path, None, "bev_map")
            if not p.is_file():
                raise MissingFileError(
                    meta_path, f"bev_map file {self.meta.bev_map!r} does not exist"
                )

    # -- frames --------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> Frame:
        r = self.records[self._position(i)]
        T_wv = self.pose_at(r.timestamp)
        return Frame(
            index=r.index,
            timestamp=r.timestamp,
            image=self.load_image(i),
            depth=self.load_depth(i),
            label=self.load_label(i),
            T_world_vehicle=T_wv,
            T_world_camera=T_wv @ self.meta.T_vehicle_camera,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _position(self, i: int) -> int:
        n = len(self.records)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a log of {n} frames")
        return i % n

    def _path(self, rel: str) -> Path:
        return self.root / rel

    def load_image(self, i: int) -> NDArray[np.uint8]:
        """(H, W, 3) uint8 RGB of frame position i."""
        return read_rgb(self._path(self.records[self._position(i)].image))

    def load_depth(self, i: int) -> NDArray[np.float32]:
        """(H, W) float32 depth of frame position i, metres, NaN unknown."""
        return read_depth(
            self._path(self.records[self._position(i)].depth),
            self.meta.depth.encoding,
            self.meta.depth.scale,
        )

    def load_label(self, i: int) -> NDArray[np.integer] | None:
        """(H, W) class ids of frame position i, or None when the log has no labels."""
        rel = self.records[self._position(i)].label
        return None if rel is None else read_label(self._path(rel))

    @property
    def timestamps(self) -> NDArray[np.float64]:
        """(F,) frame timestamps."""
        return np.array([r.timestamp for r in self.records])

    @property
    def has_labels(self) -> bool:
        return all(r.label is not None for r in self.records)

    # -- poses ---------------------------------------------------------------------
    def pose_at(self, t: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """T_world_vehicle at time(s) t (...,) -> (..., 4, 4), interpolated."""
        try:
            return interpolate_poses(self.pose_times, self.poses, t)
        except ValueError as e:
            raise ValueError(f"{self.root}: {e}") from None

    def camera_pose_at(self, t: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """T_world_camera at time(s) t."""
        return self.pose_at(t) @ self.meta.T_vehicle_camera

    # -- extras --------------------------------------------------------------------
    @cached_property
    def ego_mask(self) -> NDArray[np.bool_]:
        """(H, W) True on pixels of the own vehicle (all False when the log has none)."""
        cam = self.meta.camera
        if self.meta.ego_mask is None:
            return np.zeros((cam.height, cam.width), dtype=bool)
        return read_mask(self._path(self.meta.ego_mask))

    @cached_property
    def bev_map(self) -> BevMap | None:
        """The ground-truth BEV map, or None."""
        if self.meta.bev_map is None:
            return None
        return BevMap.load(self._path(self.meta.bev_map))

    def summary(self) -> dict[str, object]:
        t = self.timestamps
        duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
        pose_dt = np.diff(self.pose_times)
        frame_dt = np.diff(t)
        cam = self.meta.camera
        path_len = float(np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1).sum())
        return {
            "name": self.meta.name or self.root.name,
            "frames": len(self),
            "duration_s": round(duration, 3),
            "frame_rate_hz": round(1.0 / float(np.median(frame_dt)), 3) if frame_dt.size else None,
            "pose_rate_hz": round(1.0 / float(np.median(pose_dt)), 3) if pose_dt.size else None,
            "poses": len(self.pose_times),
            "path_length_m": round(path_len, 2),
            "camera": f"{cam.width}x{cam.height} fx={cam.fx:.1f} fy={cam.fy:.1f}"
            + (" distorted" if cam.has_distortion else ""),
            "depth": self.meta.depth.encoding,
            "labels": self.has_labels,
            "classes": len(self.meta.ontology.classes),
            "ego_mask": self.meta.ego_mask is not None,
            "bev_map": self.meta.bev_map is not None,
        }


def validate(path: str | os.PathLike[str], deep: bool = False) -> ValidationReport:
    """Run every check of :meth:`Log.open`, for every camera of a rig; with ``deep`` also
    decode every file.

    Never raises for a bad log: the first problem is in ``report.error``.
    """
    from vstrong.logs.rig import Rig  # the rig reads cameras through this module

    report = ValidationReport(Path(path))
    try:
        rig = Rig.open(path)
        report.summary = rig.summary()
        for log in rig:
            start = len(report.warnings)
            if deep:
                _deep_check(log, report)
            _warn(log, report)
            if rig.meta.is_rig:  # which camera each warning is about
                report.warnings[start:] = [
                    f"camera {log.camera_name}: {w}" for w in report.warnings[start:]
                ]
    except LogError as e:
        report.error = e
    return report


def _deep_check(log: Log, report: ValidationReport) -> None:
    frames_path = log.root / log.meta.frames
    known = {c.id for c in log.meta.ontology.classes}
    unknown: set[int] = set()
    for i, r in enumerate(log.records):
        try:
            log.load_image(i)
            log.load_depth(i)
            label = log.load_label(i)
        except LogError as e:
            raise type(e)(frames_path, f"{e.path.name}: {e.detail}", r.line) from e
        if label is not None and known:
            unknown |= set(np.unique(label).tolist()) - known
    if log.meta.bev_map is not None:
        _ = log.bev_map
    if unknown:
        report.warnings.append(
            f"label ids not in the ontology (treated as ignored): {sorted(unknown)}"
        )


def _warn(log: Log, report: ValidationReport) -> None:
    if len(log.records) > 1 and len(log.pose_times) > 1:
        frame_dt = float(np.median(np.diff(log.timestamps)))
        pose_dt = float(np.median(np.diff(log.pose_times)))
        if pose_dt > frame_dt * 1.001:
            report.warnings.append(
                f"poses ({1 / pose_dt:.1f} Hz) are sparser than frames ({1 / frame_dt:.1f} Hz); "
                "footprint labels will be interpolated coarsely"
            )
    if not log.meta.ontology.classes and log.has_labels:
        report.warnings.append("log has label images but an empty ontology")


def open_log(path: str | os.PathLike[str]) -> Log:
    """Shorthand for :meth:`Log.open`."""
    return Log.open(path)


__all__ = ["Frame", "Log", "LogFormatError", "ValidationReport", "open_log", "validate"]
