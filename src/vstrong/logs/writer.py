"""Writing driving logs atomically: everything goes into a hidden temp folder beside the
destination, is validated, and only then renamed into place.

What may be replaced: with ``overwrite`` only a folder that is recognisably a vstrong log
(its ``log.yaml`` says ``format: vstrong-log``, or parses as a log) or an empty folder;
anything else (a user's folder, a file, a link) is refused, overwrite or not. One writer
per output at a time: the output's lock (``.<name>.lock`` beside it) is held from the
check to the final rename.
"""

from __future__ import annotations

import io
import os
import shutil
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path, PurePosixPath
from types import TracebackType
from typing import Literal

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from vstrong.geometry import rigidity_error
from vstrong.logs.errors import OutputExistsError
from vstrong.logs.format import FORMAT_NAME, BevMap, LogMeta
from vstrong.logs.imageio import encode_depth_png16, encode_jpeg, encode_png
from vstrong.logs.log import META_FILE
from vstrong.logs.rig import Rig
from vstrong.logs.tables import FrameRecord, frames_to_csv, poses_to_csv
from vstrong.utils.atomic import (
    OutputBusyError,
    atomic_write_bytes,
    atomic_write_text,
    make_temp_dir,
    output_lock,
    replace_dir,
)

# Outputs a LogWriter of this process is writing (absolute paths). The output lock lets
# one thread nest (synthesize holds it around its LogWriter), so a second LogWriter on
# the same output in that thread is caught here instead.
_writing: set[str] = set()


def is_vstrong_log(path: str | os.PathLike[str]) -> bool:
    """True when folder ``path`` holds a ``log.yaml`` that declares ``format: vstrong-log``
    or parses as a vstrong log (one whose other fields are broken still counts)."""
    meta = Path(path) / META_FILE
    if not meta.is_file():
        return False
    try:
        text = meta.read_text(encoding="utf-8")
        doc = yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    if isinstance(doc, dict) and doc.get("format") == FORMAT_NAME:
        return True
    try:
        LogMeta.from_yaml(text, meta)
    except Exception:  # any failure to parse means it is not recognisably a log
        return False
    return True


def check_output(path: str | os.PathLike[str], overwrite: bool) -> None:
    """Raise :class:`OutputExistsError` unless a log may be written at ``path``: nothing is
    there, or ``overwrite`` is set and it is a vstrong log or an empty folder."""
    path = Path(path)
    if not os.path.lexists(path):
        return
    if path.is_symlink() or not path.is_dir():
        kind = "a symbolic link" if path.is_symlink() else "a file"
        raise OutputExistsError(
            path, f"exists and is {kind}, not a folder; a log is never written over it"
        )
    if not overwrite:
        raise OutputExistsError(
            path, "already exists (--overwrite / overwrite=True replaces a vstrong log)"
        )
    if not is_vstrong_log(path) and any(path.iterdir()):
        raise OutputExistsError(
            path,
            f"is not a vstrong log (no {META_FILE} with format: {FORMAT_NAME}) and not "
            "empty; --overwrite replaces only a vstrong log or an empty folder",
        )


class LogWriter:
    """Write a log folder. Use as a context manager::

        with LogWriter(out, meta) as w:
            w.add_frame(t, rgb, depth, label)
            w.set_poses(times, T_world_vehicle)

    Nothing appears at ``out`` until the block exits without error and the result has
    passed :meth:`Log.open`'s validation; an existing log there is replaced only with
    ``overwrite=True``, and never anything else (see :func:`check_output`). On error the
    partial folder is deleted. Entering raises :class:`OutputExistsError` or
    :class:`~vstrong.utils.atomic.OutputBusyError` (another writer holds the output).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        meta: LogMeta,
        overwrite: bool = False,
        image_format: Literal["png", "jpg"] = "png",
    ) -> None:
        self.path = Path(path)
        self.meta = meta
        self.overwrite = overwrite
        self.image_format = image_format
        self._records: dict[str, list[FrameRecord]] = {n: [] for n in meta.camera_names}
        self._poses: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._tmp: Path | None = None
        self._held = ExitStack()

    def __enter__(self) -> LogWriter:
        check_output(self.path, self.overwrite)  # before creating anything
        key = os.path.abspath(self.path)
        with ExitStack() as stack:
            stack.enter_context(output_lock(self.path))
            if key in _writing:
                raise OutputBusyError(
                    f"{self.path} is being written by another LogWriter of this process "
                    f"(PID {os.getpid()})"
                )
            _writing.add(key)
            stack.callback(_writing.discard, key)
            check_output(self.path, self.overwrite)  # again, now that no writer can race
            # Under the lock no other writer is running, so these are truly left over.
            for stale in self.path.parent.glob(f".{self.path.name}.tmp-*"):
                shutil.rmtree(stale, ignore_errors=True)
            self._tmp = make_temp_dir(self.path.parent, f".{self.path.name}.tmp-")
            self._held = stack.pop_all()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._tmp is not None
        with self._held:
            try:
                if exc_type is None:
                    self._finish()
                    # Whatever appeared at the output meanwhile (by hand, by a tool that
                    # takes no lock) is checked once more right before it is replaced.
                    check_output(self.path, self.overwrite)
                    replace_dir(self._tmp, self.path)
            finally:
                if self._tmp.exists():
                    shutil.rmtree(self._tmp, ignore_errors=True)

    @property
    def folder(self) -> Path:
        """The temp folder being written (for callers adding extra files)."""
        if self._tmp is None:
            raise RuntimeError("LogWriter is used outside its with-block")
        return self._tmp

    def _camera(self, camera: str | None) -> str:
        names = self.meta.camera_names
        if camera is None:
            if len(names) > 1:
                raise ValueError(f"this rig has cameras {list(names)}: name one (camera=...)")
            return names[0]
        if camera not in names:
            raise ValueError(f"no camera {camera!r}; the log has {list(names)}")
        return camera

    def _prefix(self, camera: str) -> str:
        """Where a camera's files go: beside its frame table (the log root for a one-camera
        log, ``cameras/<name>/`` for the standard rig layout)."""
        folder = PurePosixPath(self.meta.rig_camera(camera).frames).parent
        return "" if folder == PurePosixPath(".") else f"{folder}/"

    def add_frame(
        self,
        timestamp: float,
        image: ArrayLike,
        depth: ArrayLike,
        label: ArrayLike | None = None,
        camera: str | None = None,
    ) -> None:
        """Add a frame of ``camera`` (required for a rig of several): (H, W, 3) uint8 RGB,
        (H, W) depth metres (NaN unknown), optional (H, W) integer labels. Each camera's
        timestamps must strictly increase."""
        name = self._camera(camera)
        records = self._records[name]
        cam = self.meta.rig_camera(name).camera
        image, depth = np.asarray(image), np.asarray(depth)
        want = (cam.height, cam.width)
        if image.shape != (*want, 3) or image.dtype != np.uint8:
            raise ValueError(
                f"image must be uint8 {want[0]}x{want[1]}x3, got {image.dtype} {image.shape}"
            )
        if depth.shape != want:
            raise ValueError(f"depth must be {want}, got {depth.shape}")
        if records and not timestamp > records[-1].timestamp:
            raise ValueError(
                f"timestamp {timestamp} does not increase (last {records[-1].timestamp})"
            )
        n = len(records)
        stem = f"{self._prefix(name)}{{}}/{n:06d}"
        img_rel = f"{stem.format('images')}.{self.image_format}"
        data = encode_png(image) if self.image_format == "png" else encode_jpeg(image)
        self._write(img_rel, data)
        if self.meta.depth.encoding == "png16":
            depth_rel = f"{stem.format('depth')}.png"
            self._write(depth_rel, encode_depth_png16(depth, self.meta.depth.scale))
        else:
            depth_rel = f"{stem.format('depth')}.npy"
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(depth, dtype=np.float32), allow_pickle=False)
            self._write(depth_rel, buf.getvalue())
        label_rel = None
        if label is not None:
            label = np.asarray(label)
            if label.shape != want or not np.issubdtype(label.dtype, np.integer):
                raise ValueError(
                    f"label must be an integer {want} array, got {label.dtype} {label.shape}"
                )
            label_rel = f"{stem.format('labels')}.png"
            dtype = np.uint8 if label.max(initial=0) < 256 else np.uint16
            self._write(label_rel, encode_png(label.astype(dtype)))
        records.append(FrameRecord(n, float(timestamp), img_rel, depth_rel, label_rel, n + 2))

    def set_poses(self, timestamps: ArrayLike, T_world_vehicle: ArrayLike) -> None:
        """Set the pose table: (N,) strictly increasing times and (N, 4, 4) rigid poses."""
        t = np.asarray(timestamps, dtype=np.float64)
        T = np.asarray(T_world_vehicle, dtype=np.float64)
        if t.ndim != 1 or T.shape != (t.shape[0], 4, 4):
            raise ValueError(f"poses must be (N,) and (N, 4, 4), got {t.shape} and {T.shape}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("pose timestamps must strictly increase")
        if not np.all(np.isfinite(T)) or np.any(rigidity_error(T) > 1e-6):
            raise ValueError("poses must be finite rigid transforms")
        self._poses = (t, T)

    def set_ego_mask(self, mask: ArrayLike, camera: str | None = None) -> None:
        """(H, W) bool, True on pixels of the own vehicle seen by ``camera``."""
        name = self._camera(camera)
        cam = self.meta.rig_camera(name).camera
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (cam.height, cam.width):
            raise ValueError(f"ego mask must be {(cam.height, cam.width)}, got {mask.shape}")
        rel = f"{self._prefix(name)}ego_mask.png"
        path = self.folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, encode_png(mask.astype(np.uint8) * 255))
        if not self.meta.is_rig:
            self.meta = replace(self.meta, ego_mask=rel)
            return
        cams = tuple(replace(c, ego_mask=rel) if c.name == name else c for c in self.meta.cameras)
        self.meta = replace(self.meta, cameras=cams).for_camera(self.meta.camera_name)

    def set_bev_map(self, bev: BevMap) -> None:
        bev.save(self.folder / "bev_map.npz")
        self.meta = replace(self.meta, bev_map="bev_map.npz")

    def _write(self, rel: str, data: bytes) -> None:
        # The whole folder is a temp folder that is renamed into place only when complete,
        # so per-file temp-rename and fsync would buy nothing; _finish syncs once.
        path = self.folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    def _finish(self) -> None:
        if self._poses is None:
            raise ValueError("set_poses() was never called; a log needs a pose table")
        for name, records in self._records.items():
            if not records:
                raise ValueError(
                    f"camera {name!r} has no frame; a log needs at least one per camera"
                    if self.meta.is_rig
                    else "a log needs at least one frame"
                )
            table = self.folder / self.meta.rig_camera(name).frames
            table.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(table, frames_to_csv(records))
        atomic_write_text(self.folder / self.meta.poses, poses_to_csv(*self._poses))
        atomic_write_text(self.folder / META_FILE, self.meta.to_yaml())
        Rig.open(self.folder)  # never publish a log that would not open, in any camera
        os.sync()  # one flush for every file, before the rename publishes them
