"""A cheap fingerprint of a log's content, for caches and training records.

Anything computed from a log (labels, encoder features) is only valid for the log content
it was computed from; keying it on the folder name alone reused labels after ``log.yaml``
was edited. :func:`log_fingerprint` digests exactly the parts asked for:

=========== ==========================================================================
part        what is digested
=========== ==========================================================================
meta        the bytes of ``log.yaml`` (camera, extrinsic, vehicle, depth, ontology)
frames      the bytes of the frame table (timestamps and file paths)
poses       the bytes of the pose table
ego_mask    the bytes of the ego mask, when the log has one
images      each frame's index, image path, file size and modification time
depth       the same for the depth files
labels      the same for the ground-truth label files (frames without one are marked)
=========== ==========================================================================

The small files are hashed in full; the per-frame files by size and modification time only
(``stat``, no reading), so fingerprinting a long log costs milliseconds. An edited frame file
gets a new modification time. Copying a log without keeping times (``cp -r`` without
``-p``) changes the fingerprint: caches are then recomputed, never wrongly reused. Moving
or renaming the log folder keeps it.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING

from vstrong.logs.errors import MissingFileError

if TYPE_CHECKING:
    from vstrong.logs.log import Log

PARTS: tuple[str, ...] = ("meta", "frames", "poses", "ego_mask", "images", "depth", "labels")

TRAINING_PARTS: tuple[str, ...] = ("meta", "frames", "poses", "ego_mask", "images", "depth")
"""Everything training reads from a log (labels and features); the ground-truth labels,
read only by evaluation, are left out."""

_VERSION = b"vstrong-log-fingerprint-1\n"


def log_fingerprint(log: Log, parts: Collection[str] = TRAINING_PARTS) -> str:
    """SHA-256 (64 hex digits) of the given parts of a log (default: what training reads).

    Two logs with the same fingerprint give the same labels and features; a change to the
    calibration, vehicle, ontology, frame or pose table, ego mask, or any frame file's size
    or modification time changes it.

    Raises:
        ValueError: an unknown part name.
        MissingFileError: a file of the log disappeared since it was opened.
    """
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f"unknown log fingerprint parts {unknown}; known: {', '.join(PARTS)}")
    h = hashlib.sha256(_VERSION)
    root = log.root
    meta = log.meta
    for part in PARTS:  # fixed order, whatever order the caller gave
        if part not in parts:
            continue
        h.update(f"[{part}]\n".encode())
        if part == "meta":
            h.update(_file_bytes_digest(root / "log.yaml"))
        elif part == "frames":
            h.update(_file_bytes_digest(root / meta.frames))
        elif part == "poses":
            h.update(_file_bytes_digest(root / meta.poses))
        elif part == "ego_mask":
            if meta.ego_mask is not None:
                h.update(_file_bytes_digest(root / meta.ego_mask))
        else:
            attr = {"images": "image", "depth": "depth", "labels": "label"}[part]
            for r in log.records:
                rel = getattr(r, attr)
                if rel is None:
                    h.update(f"{r.index}\0-\n".encode())
                    continue
                st = _stat(root / rel)
                h.update(f"{r.index}\0{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _stat(path: Path) -> os.stat_result:
    try:
        return path.stat()
    except FileNotFoundError:
        raise MissingFileError(path, "file of the log disappeared after it was opened") from None


def _file_bytes_digest(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MissingFileError(path, "file of the log disappeared after it was opened") from None
    return hashlib.sha256(data).digest()
