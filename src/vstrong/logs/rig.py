"""Camera rigs: a log of several cameras opened as one camera view each, and frame groups.

A rig log (``log.yaml`` format version 2, docs/log-format.md) shares the vehicle, poses,
depth encoding and ontology between its cameras; each camera has its own calibration,
extrinsic, frame table and ego mask. :class:`Rig` opens every camera as a
:class:`~vstrong.logs.log.Log`, so labels, features and metrics run per camera with the
code written for one camera. A one-camera log opens as a rig of one camera named
:data:`~vstrong.logs.format.SINGLE_CAMERA_NAME`.

Frame groups: cameras need not be triggered together, run at one rate, or have a frame in
every group. :meth:`Rig.groups` gathers, in time order, each camera's frames that lie within
``group_tolerance_s`` of a group's first frame, at most one frame per camera per group.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vstrong.logs.errors import RigLogError
from vstrong.logs.format import LogMeta
from vstrong.logs.log import META_FILE, Log, _resolve_inside, read_camera_frames, read_meta
from vstrong.logs.tables import read_poses_csv


@dataclass(frozen=True)
class FrameGroup:
    """Frames of several cameras taken at about one time."""

    timestamp: float
    """The earliest member's timestamp, seconds."""
    members: Mapping[str, int]
    """Camera name -> frame position in that camera's :class:`Log`."""


def group_frames(
    stamps: Mapping[str, Sequence[float] | np.ndarray], tolerance_s: float
) -> list[FrameGroup]:
    """Group the frames of several cameras by time.

    Args:
        stamps: camera name -> (F_c,) strictly increasing frame timestamps.
        tolerance_s: a frame joins the open group when it is at most this much after the
            group's first frame and its camera has no frame in the group yet.

    Returns:
        The groups in time order; every frame is in exactly one group. Ties in time are
        taken in the mapping's camera order.
    """
    order = list(stamps)
    events = sorted(
        (float(t), order.index(cam), pos)
        for cam, ts in stamps.items()
        for pos, t in enumerate(np.asarray(ts, dtype=np.float64))
    )
    groups: list[FrameGroup] = []
    start = 0.0
    members: dict[str, int] = {}
    for t, ci, pos in events:
        cam = order[ci]
        if members and (t - start > tolerance_s or cam in members):
            groups.append(FrameGroup(start, members))
            members = {}
        if not members:
            start = t
        members[cam] = pos
    if members:
        groups.append(FrameGroup(start, members))
    return groups


class Rig:
    """Every chosen camera of a log, each a :class:`Log` view sharing the poses.

    ``rig[name]`` is one camera's log, ``rig.names`` their order, iteration yields the logs.
    """

    def __init__(self, root: Path, meta: LogMeta, logs: Mapping[str, Log]) -> None:
        self.root = root
        self.meta = meta
        """The rig's metadata (top-level camera fields are the first camera's)."""
        self.logs = dict(logs)

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str],
        cameras: Sequence[str] | None = None,
        check_files: bool = True,
    ) -> Rig:
        """Open and validate the log at ``path``, every camera or the ``cameras`` named.

        Raises:
            RigLogError: a named camera is not in the log (the message lists those it has).
            LogError: any problem of :meth:`Log.open`, for any camera.
        """
        root = Path(path)
        meta = read_meta(root)
        names = select_cameras(meta, cameras, root / META_FILE)
        # The first frame table is read before the poses, as for one camera, so a table
        # problem is reported the same way whichever reader met it.
        first = read_camera_frames(root, meta.for_camera(names[0]))
        poses_path = _resolve_inside(root, meta.poses, root / META_FILE, None, "poses")
        pose_times, poses = read_poses_csv(poses_path)
        logs = {
            n: Log.open_camera(
                root, meta.for_camera(n), pose_times, poses, check_files, first if i == 0 else None
            )
            for i, n in enumerate(names)
        }
        return cls(root, meta, logs)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.logs)

    def __getitem__(self, name: str) -> Log:
        try:
            return self.logs[name]
        except KeyError:
            raise RigLogError(
                self.root / META_FILE, f"no camera {name!r}; open: {', '.join(self.names)}"
            ) from None

    def __iter__(self) -> Iterator[Log]:
        return iter(self.logs.values())

    def __len__(self) -> int:
        return len(self.logs)

    def groups(self, tolerance_s: float | None = None) -> list[FrameGroup]:
        """The frame groups (see :func:`group_frames`); tolerance defaults to the log's."""
        tol = self.meta.group_tolerance_s if tolerance_s is None else tolerance_s
        return group_frames({n: lg.timestamps for n, lg in self.logs.items()}, tol)

    def summary(self) -> dict[str, object]:
        """A one-camera log's summary, or the rig's: shared facts, then one line per camera."""
        first = next(iter(self.logs.values()))
        base = first.summary()
        if not self.meta.is_rig:
            return base
        out: dict[str, object] = {
            k: base[k]
            for k in ("name", "duration_s", "poses", "pose_rate_hz", "path_length_m", "depth")
        }
        out["cameras"] = len(self.logs)
        out["frame_groups"] = len(self.groups())
        for name, lg in self.logs.items():
            s = lg.summary()
            rate = f" at {s['frame_rate_hz']} Hz" if s["frame_rate_hz"] else ""
            count = f"{s['frames']} frame{'s' if s['frames'] != 1 else ''}"
            out[f"camera {name}"] = (
                f"{count}{rate}, {s['camera']}"
                + (", ego mask" if s["ego_mask"] else "")
                + (", labels" if s["labels"] else "")
            )
        out["bev_map"] = base["bev_map"]
        return out


def select_cameras(meta: LogMeta, cameras: Sequence[str] | None, where: Path) -> list[str]:
    """The camera names to open, in the log's order; ``None`` or empty means all.

    Raises:
        RigLogError: a name the log does not have, or one named twice.
    """
    have = meta.camera_names
    if not cameras:
        return list(have)
    unknown = [c for c in cameras if c not in have]
    if unknown:
        raise RigLogError(
            where, f"no camera {', '.join(map(repr, unknown))}; the log has {', '.join(have)}"
        )
    if len(set(cameras)) != len(cameras):
        raise RigLogError(where, f"a camera is named twice in {list(cameras)}")
    return [c for c in have if c in cameras]


def parse_camera_list(text: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``"front,left"`` (a CLI flag) -> ``("front", "left")``; None or ``"all"`` -> None.

    Raises:
        RigLogError: an empty name (``"front,,left"``).
    """
    if text is None:
        return None
    parts = text.split(",") if isinstance(text, str) else list(text)
    names = tuple(p.strip() for p in parts)
    if names == ("all",):
        return None
    if not names or any(not n for n in names):
        raise RigLogError(Path("--cameras"), f"expected names separated by commas, got {text!r}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise RigLogError(Path("--cameras"), f"{', '.join(twice)} named twice in {text!r}")
    return names


def open_rig(path: str | os.PathLike[str], cameras: Sequence[str] | None = None) -> Rig:
    """Shorthand for :meth:`Rig.open`."""
    return Rig.open(path, cameras)


def open_cameras(
    paths: Sequence[str | os.PathLike[str] | Log], cameras: Sequence[str] | None = None
) -> list[Log]:
    """One :class:`Log` per camera of every log in ``paths`` (already open logs pass).

    ``cameras`` keeps only those names; a log that has none of them is an error, so a
    misspelt name never trains on nothing. A one-camera log passes whatever is asked only
    when it is asked for its own name or nothing.
    """
    out: list[Log] = []
    for p in paths:
        if isinstance(p, Log):
            if cameras and p.camera_name not in cameras:
                raise RigLogError(
                    p.root / META_FILE,
                    f"camera {p.camera_name!r} is not one of {', '.join(cameras)}",
                )
            out.append(p)
            continue
        out.extend(Rig.open(p, cameras))
    return out


__all__ = [
    "FrameGroup",
    "Rig",
    "group_frames",
    "open_cameras",
    "open_rig",
    "parse_camera_list",
    "select_cameras",
]
