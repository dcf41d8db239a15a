"""Combine one-camera logs of one drive into a rig log.

A lab may import each camera of a robot on its own (one ``vstrong import`` per camera), or
render one synthetic drive from several mounts; their logs share the vehicle's poses. This
joins them into one rig log, each source log becoming a named camera with its own
calibration, extrinsic, frames and ego mask.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from vstrong.logs.errors import RigLogError
from vstrong.logs.format import check_camera_name, rig_camera
from vstrong.logs.log import META_FILE, Log
from vstrong.logs.writer import LogWriter


def _check_same_drive(first: Log, other: Log) -> None:
    where = other.root / META_FILE
    if not (
        first.pose_times.shape == other.pose_times.shape
        and np.array_equal(first.pose_times, other.pose_times)
        and np.allclose(first.poses, other.poses, atol=1e-9)
    ):
        raise RigLogError(
            where, f"its poses differ from {first.root}'s: only logs of one drive combine"
        )
    for what in ("vehicle", "ontology", "depth"):
        if getattr(first.meta, what) != getattr(other.meta, what):
            raise RigLogError(where, f"its {what} differs from {first.root}'s")


def combine_logs(
    cameras: Mapping[str, str | os.PathLike[str] | Log],
    out: str | os.PathLike[str],
    overwrite: bool = False,
    name: str | None = None,
) -> Path:
    """Write one rig log at ``out`` from one-camera logs of the same drive.

    Args:
        cameras: camera name -> one-camera log (folder or open log), in rig order.
        out: the rig log folder to write (atomically, see :class:`LogWriter`).
        overwrite: replace an existing log at ``out``.
        name: the rig's name (default: the first log's).

    Raises:
        RigLogError: a bad camera name, a source that is itself a rig, or sources whose
            poses, vehicle, ontology or depth encoding differ.
    """
    if not cameras:
        raise ValueError("combine_logs needs at least one camera")
    logs = {n: lg if isinstance(lg, Log) else Log.open(lg) for n, lg in cameras.items()}
    first = next(iter(logs.values()))
    for cam, lg in logs.items():
        try:
            check_camera_name(cam)
        except ValueError as e:
            raise RigLogError(lg.root / META_FILE, str(e)) from None
        if lg.meta.is_rig:
            raise RigLogError(lg.root / META_FILE, "is already a rig; combine one-camera logs")
        _check_same_drive(first, lg)
    rig = tuple(rig_camera(n, lg.meta.camera, lg.meta.T_vehicle_camera) for n, lg in logs.items())
    meta = replace(
        first.meta,
        name=name if name is not None else first.meta.name,
        cameras=rig,
        camera_name=rig[0].name,
        frames=rig[0].frames,
        ego_mask=None,
        source={"combined": {n: str(lg.root) for n, lg in logs.items()}},
    ).for_camera(rig[0].name)
    with LogWriter(out, meta, overwrite=overwrite) as w:
        for cam, lg in logs.items():
            for i, r in enumerate(lg.records):
                w.add_frame(
                    r.timestamp, lg.load_image(i), lg.load_depth(i), lg.load_label(i), camera=cam
                )
            if lg.meta.ego_mask is not None:
                w.set_ego_mask(lg.ego_mask, camera=cam)
        w.set_poses(first.pose_times, first.poses)
        if first.meta.bev_map is not None and first.bev_map is not None:
            w.set_bev_map(first.bev_map)
    return Path(out)


__all__ = ["combine_logs"]
