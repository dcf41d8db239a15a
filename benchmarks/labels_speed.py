"""Speed of the label stage at 640x480 (targets on 2 cores: labels must keep up with a camera).

- footprint projection + occlusion + fill + sampling: < 5 ms per frame
- classical mask proposer: < 150 ms per frame

The footprint part runs on an analytic scene (ground plane seen by a pitched camera, a
curving drive, 300 horizon samples, a box on the path); the proposer on a synthetic
forest-trail frames when ``vstrong.sim`` works (also reporting mask precision and growth
against the ground truth, the measurement behind the default classical method), else on a
textured analytic image.

    .venv/bin/python benchmarks/labels_speed.py [--repeats 200]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from vstrong.geometry import (
    CameraIntrinsics,
    make_se3,
    pixel_grid,
    pixel_rays,
    rotation_about_z,
)
from vstrong.labels import (
    FootprintConfig,
    ProposerConfig,
    SamplingConfig,
    allowed_pixels,
    create_proposer,
    footprint_labels,
    frame_rng,
    horizon_poses,
    sample_inside_outside,
    select_mask,
)

W, H = 640, 480


def scene() -> tuple:
    cam = CameraIntrinsics(W, H, 380.0, 380.0, 319.5, 239.5)
    pitch = np.deg2rad(12.0)
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = np.cos(pitch), np.sin(pitch)
    R = R @ np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    T_vc = make_se3(R, [2.0, 0.0, 1.8])
    n = 600  # 50 Hz at 3 m/s, a gentle left curve
    t = np.arange(n) / 50.0
    yaw = 0.05 * t
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1) * 0.06, axis=0)
    T = make_se3(rotation_about_z(yaw), np.concatenate([xy, np.zeros((n, 1))], 1))
    # Depth of the ground plane, with a box 9 m ahead standing in front of it.
    rays = pixel_rays(pixel_grid(W, H), cam.K)
    d_v = rays @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ground = np.where(d_v[..., 2] < 0, -1.8 / d_v[..., 2], np.nan)
    box = (np.abs(rays[..., 0]) < 0.15) & (rays[..., 1] > -0.05) & (rays[..., 1] < 0.1)
    depth = np.where(box, np.minimum(np.nan_to_num(s_ground, nan=np.inf), 9.0), s_ground)
    ego = np.zeros((H, W), dtype=bool)
    ego[-40:] = True
    return cam, T_vc, t, T, depth.astype(np.float32), ego


def bench_footprint(repeats: int) -> float:
    cam, T_vc, t, T, depth, ego = scene()
    fc, sc = FootprintConfig(), SamplingConfig()
    times = []
    for k in range(repeats + 5):
        t0 = time.perf_counter()
        ht, hT = horizon_poses(t, T, float(t[k % 200]), fc)
        fp = footprint_labels(hT, T_vc, cam, 1.6, depth, ego, fc, horizon_times=ht)
        allowed = allowed_pixels(ego, depth, sc.exclude_unknown_depth)
        rng = frame_rng(sc.seed, k)
        sample_inside_outside(fp.traj_mask, allowed, sc.traj_positives, sc.traj_negatives, rng)
        if k >= 5:  # warm-up excluded
            times.append(time.perf_counter() - t0)
    assert fp.traj_mask.sum() > 1000 and (fp.traces.state == 3).any()
    return 1e3 * float(np.median(times))


def proposer_frames() -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(image, trajectory prior, GT traversable or None) frames at 640x480."""
    try:
        from vstrong.labels import LabelConfig, compute_frame_labels
        from vstrong.logs import Log
        from vstrong.sim import SimConfig, synthesize

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "log"
            synthesize(SimConfig(biome="forest-trail", frames=4, width=W, height=H), out)
            log = Log.open(out)
            none = LabelConfig(proposer=ProposerConfig(name="none"))
            frames = []
            for i in range(len(log)):
                fl = compute_frame_labels(log, i, none, None)
                label = log.load_label(i)
                trav = log.meta.ontology.traversability(label) if label is not None else None
                frames.append((log.load_image(i), fl.traj_mask, trav))
            print(f"proposer frames: {len(frames)} vstrong.sim forest-trail frames, 640x480")
            return frames
    except Exception as e:  # any sim failure falls back to the analytic image
        print(f"proposer frame: analytic texture (sim unavailable: {type(e).__name__}: {e})")
    from skimage import data

    rng = np.random.default_rng(0)
    grass = np.tile(data.grass(), (1, 2))[:H, :W].astype(np.float64)
    img = np.stack([grass * 0.4, grass * 0.8, grass * 0.3], -1)
    yy, xx = np.mgrid[0:H, 0:W]
    trail = (yy > 200) & (np.abs(xx - 320) < (yy - 200) * 1.2 + 20)
    img[trail] = np.array([150.0, 115.0, 80.0]) + rng.normal(0, 12, (trail.sum(), 3))
    img[:200] = [150, 190, 235]
    prior = (yy > 330) & (np.abs(xx - 320) < (yy - 200) * 0.4)
    trav = np.where(trail, 1, np.where(yy < 200, -1, 0)).astype(np.int8)
    return [(np.clip(img, 0, 255).astype(np.uint8), prior, trav)]


def bench_proposer(frames: list, repeats: int, method: str) -> dict[str, float]:
    """Median time per frame, and precision / growth of the selected masks vs the GT."""
    prop = create_proposer(ProposerConfig(classical_method=method))
    times, tp, pred, traj_tp = [], 0, 0, 0
    for img, prior, trav in frames:
        pts = np.argwhere(prior)[:8, ::-1].astype(np.float32)
        for k in range(repeats + 1):
            t0 = time.perf_counter()
            masks, scores = prop.propose(img, pts, prior=prior)
            j, _ = select_mask(masks, scores, int(0.01 * W * H), int(0.9 * W * H))
            if k >= 1:
                times.append(time.perf_counter() - t0)
        if j is not None and trav is not None:
            m = masks[j] & (trav >= 0)
            tp += int((m & (trav == 1)).sum())
            pred += int(m.sum())
            traj_tp += int((prior & (trav == 1)).sum())
    return {
        "ms": 1e3 * float(np.median(times)),
        "precision": tp / max(pred, 1),
        "growth": tp / max(traj_tp, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--proposer-repeats", type=int, default=3)
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(
        f"{os.cpu_count()} cores, load average {load:.2f} (timings stretch when other "
        "processes share the cores)"
    )
    ms = bench_footprint(args.repeats)
    print(
        f"footprint+occlusion+fill+sampling 640x480, T=300: {ms:.2f} ms/frame "
        f"(target < 5 ms) {'OK' if ms < 5 else 'SLOW'}"
    )
    frames = proposer_frames()
    for method in ("superpixels", "grabcut"):
        r = bench_proposer(frames, args.proposer_repeats, method)
        print(
            f"classical proposer ({method}) 640x480: {r['ms']:.1f} ms/frame "
            f"(target < 150 ms) {'OK' if r['ms'] < 150 else 'SLOW'}; selected mask precision "
            f"{r['precision']:.3f}, traversable area {r['growth']:.2f}x the trajectory mask's"
        )


if __name__ == "__main__":
    main()
