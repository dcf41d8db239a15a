"""Synthetic logs for tests, made with the project's own simulator (nothing is downloaded),
and the simulator tests' sizes and wheel-point check."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vstrong.geometry import se3_inverse, transform_points, wheel_contact_points
from vstrong.logs import Log


def make_sim_log(
    root: Path,
    biome: str = "forest-trail",
    frames: int = 8,
    seed: int = 0,
    width: int = 96,
    height: int = 72,
) -> Path:
    from vstrong.sim import SimConfig, synthesize

    out = root / f"{biome}-s{seed}-{frames}f-{width}x{height}"
    if not out.exists():
        synthesize(
            SimConfig(biome=biome, frames=frames, seed=seed, width=width, height=height),
            out,
            progress=False,
        )
    return out


# 160x120 keeps rendering cheap; 2 Hz frames over 10 s of driving cover ~30 m per biome.
SMALL = dict(width=160, height=120, frames=20, frame_rate=2.0, preview_frames=3)


def wheel_points_on_traversable(
    log: Log, horizon: int = 300, tol_abs: float = 0.3, tol_rel: float = 0.05
) -> tuple[int, int]:
    """Project the future wheel contact points of each frame (as footprint labelling does:
    next ``horizon`` poses, in front of the camera, inside the image, not occluded by the
    measured depth, off the ego mask) and count (on traversable pixels, all such points)."""
    cam, meta = log.meta.camera, log.meta
    K = cam.K
    trav_total = n_total = 0
    ego = log.ego_mask
    for i in range(len(log)):
        f = log[i]
        j0 = int(np.searchsorted(log.pose_times, f.timestamp, side="right"))
        future = log.poses[j0 : j0 + horizon]
        left, right = wheel_contact_points(future, meta.vehicle.track_width)
        pts = np.concatenate([left, right])
        pc = transform_points(se3_inverse(f.T_world_camera), pts)
        z = pc[:, 2]
        ok = z > 0.1
        uv = np.full((len(pc), 2), -1.0)
        uv[ok] = (pc[ok, :2] / z[ok, None]) @ K[:2, :2].T + K[:2, 2]
        col, row = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok &= (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        idx = np.nonzero(ok)[0]
        d = f.depth[row[idx], col[idx]]
        visible = ~(z[idx] > d + tol_abs + tol_rel * z[idx])  # NaN depth: unknown -> kept
        visible &= ~ego[row[idx], col[idx]]
        idx = idx[visible]
        trav = log.meta.ontology.traversability(f.label[row[idx], col[idx]])
        trav_total += int((trav == 1).sum())
        n_total += len(idx)
    return trav_total, n_total


def make_two_camera_rig(root: Path, frames: int = 8) -> Path:
    """One synthetic drive seen by two cameras, joined into a rig: ``front`` (the default
    mount) and ``low`` (pitched 30 degrees down, so it sees the ground nearer the car)."""
    from vstrong.logs.combine import combine_logs
    from vstrong.sim import SimConfig, synthesize

    out = root / f"rig-{frames}f"
    if out.exists():
        return out
    logs = {}
    for name, pitch in (("front", 12.0), ("low", 30.0)):
        cfg = SimConfig(frames=frames, seed=0, width=96, height=72, camera_pitch_deg=pitch)
        logs[name] = synthesize(cfg, root / f"{name}-{frames}f", progress=False)
    return combine_logs(logs, out)
