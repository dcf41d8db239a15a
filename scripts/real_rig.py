"""Predictions and fused costmaps on the real multi-camera frames (TRADR 2022, Husky 2022,
MARV 2024): the figures and pictures of docs/real-images.md, "Camera rigs".

Usage::

    .venv/bin/python scripts/real_rig.py --out /work/runs/real-rig

For each rig of ``--data`` (``../shared/data``) the script

1. imports it as one rig log with every camera (``vstrong import folder --cameras all``,
   the commands of docs/import-folder.md, at ``vstrong experiment real``'s import size:
   640x400, 400x525 for the portrait TRADR cameras), under ``OUT/logs`` (reused);
2. scores the demo model (``--run``, trained on a synthetic forest drive) against each
   camera's geometric truth (``vstrong.evaluation.evaluate`` with ``truth="geometric"``,
   ``metrics["cameras"]``): AUROC, and the share of ground and of obstacle pixels at cost
   >= 0.5 (``false_lethal_rate`` and ``lethal_recall`` at the default lethal level 0.5);
3. where the rig has a trajectory (TRADR, Husky under its held first pose), trains
   V-STRONG on the rig log itself, every camera (the per-frame training of
   ``vstrong experiment real``: 150 epochs of one step, 20 m footprint horizon, mask weight
   0.05, seed 0, calibration fitted on the training frame) and scores it the same way;
4. feeds the frame group (every camera's image with its LiDAR depth from the log; a camera
   without any depth falls back to the runtime's flat ground) and the poses into
   ``RigRuntime`` and draws the fused rolling costmap; the coverage is the share of the
   cells within 10 m of the robot that are known, front camera alone against all cameras;
5. writes the pictures ``docs/images/real-rig-<rig>.png`` (one row per camera: image with
   the ego mask's outline, cost, uncertainty) and ``docs/images/real-rig-<rig>-bev.png``,
   and ``OUT/results.json`` and ``OUT/tables.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Polygon
from numpy.typing import NDArray

from vstrong.evaluation.evaluate import EvalConfig, evaluate
from vstrong.inference import Predictor
from vstrong.logs import Rig, open_cameras
from vstrong.runtime import PoseSample, RuntimeConfig
from vstrong.runtime.rig import RigOutput, RigRuntime
from vstrong.runtime.rig_replay import rig_log_source
from vstrong.training import TrainConfig, train
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text

HIGH_COST = 0.5
"""The cost at or above which a pixel counts as high (the costmap's default lethal level)."""
COVERAGE_RADIUS_M = 10.0
"""Cells whose centre lies within this distance of the robot count for the coverage."""


def vehicle_flags(
    track: float, wheelbase: float, length: float, width: float, rear: float
) -> list[str]:
    """The ``--vehicle.*`` import flags of a robot's size (metres)."""
    values = {"track-width": track, "wheelbase": wheelbase, "length": length, "width": width}
    values["rear-overhang"] = rear
    return [a for k, v in values.items() for a in (f"--vehicle.{k}", str(v))]


TRADR = vehicle_flags(0.5, 0.6, 1.0, 0.6, 0.5)
# The sizes of docs/import-folder.md's commands (Clearpath's Husky A200; MARV with its
# flippers): the geometric truth leaves out the points on the robot's footprint and the
# costmap draws it, so the format's 3.5 m car would hide the near ground.
HUSKY = vehicle_flags(0.571, 0.512, 0.99, 0.67, 0.495)
MARV = vehicle_flags(0.5, 0.51, 1.33, 0.6, 0.665)
LIDAR = ["--poses-frame", "T_base_link__os_sensor"]
HUSKY_CAVEAT = (
    "Husky: the first pose comes 7.0 s after the image; the image gets that pose assuming "
    "the robot stood there (its footprint labels and its costmap pose rest on that)"
)


@dataclass(frozen=True)
class RigData:
    """One rig of the data folder and how it is imported (docs/import-folder.md)."""

    key: str
    folder: str
    title: str
    resize: tuple[int, int]
    flags: tuple[str, ...]
    trajectory: bool = True
    caveat: str | None = None


RIGS = (
    RigData(
        "tradr-2022",
        "monoforce-tradr-2022",
        "TRADR 2022",
        (400, 525),
        ("--undistort", *LIDAR, *TRADR, "--max-pose-gap", "6", "--resample-hz", "2"),
    ),
    RigData(
        "husky-2022",
        "monoforce-husky-2022",
        "Husky 2022",
        (640, 400),
        (
            *LIDAR,
            "--vehicle-key",
            "T_base_link__base_footprint",
            "--hold-first-pose",
            "7.1",
            "--resample-hz",
            "2",
            "--max-pose-gap",
            "1.5",
            *HUSKY,
        ),
        caveat=HUSKY_CAVEAT,
    ),
    RigData(
        "marv-2024",
        "monoforce-marv-2024",
        "MARV 2024",
        (640, 400),
        (*LIDAR, "--vehicle-key", "T_base_link__base_footprint", "--no-trajectory", *MARV),
        trajectory=False,
    ),
)


def import_rig(rig: RigData, data: Path, logs: Path, repo: Path) -> Path:
    """The rig log of ``rig`` under ``logs`` (imported with ``vstrong import folder``
    unless it is already there)."""
    out = logs / rig.key
    if (out / "log.yaml").is_file():
        return out
    src = data / rig.folder
    cmd = [
        str(Path(sys.executable).with_name("vstrong")),
        "import",
        "folder",
        "--images",
        str(src / "images"),
        "--camera-info",
        str(src / "calibration/cameras"),
        "--extrinsics",
        str(src / "calibration/transformations.yaml"),
        "--cameras",
        "all",
        "--poses",
        str(src / "poses/lidar_poses.csv"),
        "--clouds",
        str(src / "clouds"),
        *rig.flags,
        "--resize",
        *map(str, rig.resize),
        "--ego-mask",
        str(repo / "data/ego_masks" / f"{rig.key}.yaml"),
        "--name",
        rig.key,
        "--out",
        str(out),
    ]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return out


def cameras_with_depth(log: Path) -> list[str]:
    """The cameras of the rig log whose first frame has any LiDAR depth (a camera without
    any has no geometric truth: the TRADR up camera sees the sky)."""
    rig = Rig.open(log)
    return [n for n in rig.names if np.isfinite(rig[n].load_depth(0)).any()]


def self_train_config() -> TrainConfig:
    """``vstrong experiment real``'s per-frame training (RealConfig defaults): 150 epochs
    (one step each on one labelled frame, so ``min_steps`` 100 does not add any), a 20 m
    footprint horizon, mask weight 0.05, seed 0; the calibration fitted on the training
    frame (``holdout_every`` 0: a one-frame log has no other)."""
    t = TrainConfig()
    fp = dataclasses.replace(t.labels.footprint, horizon=20.0, horizon_unit="metres")
    return dataclasses.replace(
        t,
        labels=dataclasses.replace(t.labels, footprint=fp),
        optim=dataclasses.replace(t.optim, epochs=150),
        loss=dataclasses.replace(t.loss, mask_weight=0.05),
        calibration=dataclasses.replace(t.calibration, holdout_every=0),
        seed=0,
    )


def self_train(log: Path, out: Path) -> Path:
    """V-STRONG trained on every camera of the rig log (cached in ``out``)."""
    if not (out / "model.yaml").is_file():
        train(self_train_config(), open_cameras([log]), out, progress=False)
    return out


def score(run: Path, log: Path, out: Path, cameras: list[str]) -> dict[str, Any]:
    """Per-camera figures against the geometric truth (``metrics["cameras"]``; cached)."""
    path = out / "metrics.json"
    if not path.is_file():
        evaluate(run, log, out, EvalConfig(truth="geometric"), progress=False, cameras=cameras)
    metrics = json.loads(path.read_text())
    per = dict(metrics.get("cameras") or {cameras[0]: metrics})
    if len(per) > 1:
        per["pooled"] = metrics
    return {
        name: {
            "auroc": m.get("auroc"),
            "row_reference_auroc": m.get("row_reference_auroc"),
            "ground_pixels": m.get("n_positive"),
            "obstacle_pixels": m.get("n_negative"),
            "ground_high": m.get("false_lethal_rate"),
            "obstacle_high": m.get("lethal_recall"),
            "uncertainty_mean": m.get("uncertainty_mean"),
            "uncertainty_error_auroc": m.get("uncertainty_error_auroc"),
        }
        for name, m in per.items()
    }


def fuse(
    predictor: Predictor, log: Path, cameras: list[str] | None, lidar: bool = True
) -> tuple[RigOutput, dict[str, Any]]:
    """The rig runtime's fused map of the frame group (``cameras``, default all).

    Every pose sample of the log goes in first, then every camera's frame (its LiDAR
    depth; none, so flat ground, where the log has no depth or with ``lidar`` off), then
    one step, with the runtime's default settings (each rig's table has a pose sample at
    the image stamp, so the 0.25 s pose-gap limit does not bite)."""
    source = rig_log_source(log, cameras, use_depth=lidar)
    rt = RigRuntime(predictor, source.specs, RuntimeConfig())
    for t, T in zip(source.pose_times, source.poses, strict=True):
        rt.add_pose(PoseSample(float(t), T))
    depth_of: dict[str, str] = {}
    for frame in source.frames():
        depth_of[frame.camera.frame_id] = "lidar" if frame.depth is not None else "flat ground"
        rt.add_frame(frame)
    out = rt.step()
    if out is None or len(out.cameras) != len(source.specs):
        raise SystemExit(f"{log}: the rig runtime skipped frames: {rt.last_skip}")
    return out, depth_of


def coverage(out: RigOutput, radius: float = COVERAGE_RADIUS_M) -> float:
    """Share of the fused map's cells within ``radius`` of the robot that are known."""
    rows, cols = np.mgrid[0 : out.height, 0 : out.width]
    x = out.origin_xy[0] + (cols + 0.5) * out.resolution
    y = out.origin_xy[1] + (rows + 0.5) * out.resolution
    near = np.hypot(x - out.T_odom_base[0, 3], y - out.T_odom_base[1, 3]) <= radius
    return float(np.isfinite(out.cost[near]).mean())


def mask_outline(mask: NDArray[np.bool_], width: int = 3) -> NDArray[np.bool_]:
    """(H, W) bool: the mask's pixels within ``width`` pixels of a pixel outside it (a
    band wide enough to see in a downscaled picture)."""
    inner = mask.copy()
    for _ in range(width):
        m = np.pad(inner, 1, mode="edge")
        inner = m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return mask & ~inner


def save_small(fig: Any, path: Path, dpi: int = 90) -> None:
    """Save ``fig`` as a 256-colour dithered PNG (a photo grid in full colour is several
    times larger than the docs want), written atomically."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", pad_inches=0.05)
    plt.close(fig)
    img = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
    small = img.quantize(palette=img.quantize(256), dither=Image.Dither.FLOYDSTEINBERG)
    out = io.BytesIO()
    small.save(out, format="png", optimize=True)
    atomic_write_bytes(path, out.getvalue())


def overlay(
    image: NDArray[np.uint8], value: NDArray[np.floating], cmap: str = "RdYlGn_r"
) -> NDArray[np.float64]:
    """(H, W, 3) float: ``value`` in [0, 1] coloured by ``cmap`` over a dimmed image."""
    colours = plt.get_cmap(cmap)(np.nan_to_num(np.clip(value, 0.0, 1.0)))[..., :3]
    return 0.35 * image / 255.0 + 0.65 * colours


def titled_layout(fig: Any, title: str) -> None:
    """A figure title, wrapped to the figure's width, above tight-laid-out panels
    (tight_layout alone ignores it)."""
    chars = int(fig.get_figwidth() * 17)
    text = "\n".join(textwrap.fill(part, chars) for part in title.split("\n"))
    fig.suptitle(text, fontsize=7)
    top = 1.0 - (0.12 + 0.13 * (text.count("\n") + 1)) / fig.get_figheight()
    fig.tight_layout(rect=(0.0, 0.0, 1.0, top))


def camera_grid(rig: RigData, log: Path, preds: dict[str, dict[str, Any]], path: Path) -> None:
    """One row per camera: image + ego mask outline (magenta) | cost | uncertainty of the
    demo model | cost of the self-trained one (where there is one). Ego-mask pixels are
    greyed in the model tiles: the costmap and the scores leave them out."""
    r = Rig.open(log)
    h, w = r[r.names[0]].load_image(0).shape[:2]
    cols = 2 + len(preds)
    n = len(r.names)
    tile = 1.75 if h > w else 2.3
    fig, axes = plt.subplots(n, cols, figsize=(cols * tile, n * tile * h / w * 1.08 + 0.3))
    for i, name in enumerate(r.names):
        img, ego = r[name].load_image(0), r[name].ego_mask
        shown = img.astype(np.float64) / 255.0
        shown[mask_outline(ego)] = (1.0, 0.0, 1.0)
        demo = preds["demo"][name]
        tiles = [(shown, f"{name}: image, ego mask"), (overlay(img, demo.cost), "cost, demo")]
        if demo.uncertainty is not None:
            tiles.append((overlay(img, demo.uncertainty, "magma"), "uncertainty, demo"))
        for label, p in preds.items():
            if label != "demo":
                tiles.append((overlay(img, p[name].cost), f"cost, {label}"))
        for ax, (t, head) in zip(axes[i], tiles, strict=False):
            if head.startswith(("cost", "uncert")):
                t[ego] = 0.5
            ax.imshow(t)
            ax.set_title(head, fontsize=6, pad=2)
        for ax in axes[i]:
            ax.axis("off")
    head = f"{rig.title}: cost green 0 .. red 1, uncertainty dark 0 .. light 1, ego mask grey"
    titled_layout(fig, head)
    save_small(fig, path)


def occupancy_rgba(out: RigOutput) -> NDArray[np.float64]:
    """(height, width, 4) colours of the published OccupancyGrid data (row 0 at the
    origin): graded 0 .. 99 green to orange, lethal 100 dark red, unknown -1 grey."""
    occ = np.asarray(out.occupancy, dtype=np.int16).reshape(out.height, out.width)
    graded = np.clip(occ / 100.0 / (2 * HIGH_COST), 0.0, 1.0) * 0.75
    rgba = plt.get_cmap("RdYlGn_r")(graded)
    rgba[occ >= 100] = (0.45, 0.0, 0.05, 1.0)
    rgba[occ < 0] = (0.6, 0.6, 0.6, 1.0)
    return rgba


def draw_map(ax: Any, out: RigOutput, vehicle: Any, title: str) -> None:
    """The fused map (odom frame, +y up), unknown grey, the robot's footprint and heading
    (blue) and the coverage circle."""
    x0, y0 = out.origin_xy
    ext = (x0, x0 + out.width * out.resolution, y0, y0 + out.height * out.resolution)
    ax.imshow(occupancy_rgba(out), origin="lower", extent=ext, interpolation="nearest")
    T = out.T_odom_base
    back, front = -vehicle.rear_overhang, vehicle.length - vehicle.rear_overhang
    half = vehicle.width / 2
    corners = np.array([[back, -half], [front, -half], [front, half], [back, half]])
    xy = corners @ T[:2, :2].T + T[:2, 3]
    ax.add_patch(Polygon(xy, closed=True, fill=False, edgecolor="blue", linewidth=1.5))
    nose = T[:2, 3] + T[:2, 0] * (front + 1.0)
    ax.plot([T[0, 3], nose[0]], [T[1, 3], nose[1]], color="blue", linewidth=1.0)
    ax.add_patch(Circle(T[:2, 3], COVERAGE_RADIUS_M, fill=False, edgecolor="black", linestyle=":"))
    r = COVERAGE_RADIUS_M + 3
    ax.set_xlim(T[0, 3] - r, T[0, 3] + r)
    ax.set_ylim(T[1, 3] - r, T[1, 3] + r)
    ax.set_xlabel("odom x (m)", fontsize=6)
    ax.set_ylabel("odom y (m)", fontsize=6)
    ax.tick_params(labelsize=5)
    ax.set_title(title, fontsize=6)


def bev_picture(
    rig: RigData, maps: dict[str, RigOutput], vehicle: Any, cover: dict[str, float], path: Path
) -> None:
    """The fused costmaps side by side (front camera alone, then each model's all-camera
    map)."""
    fig, axes = plt.subplots(1, len(maps), figsize=(2.9 * len(maps), 3.1), squeeze=False)
    for ax, (label, out) in zip(axes[0], maps.items(), strict=True):
        draw_map(ax, out, vehicle, f"{label}\nknown within 10 m: {100 * cover[label]:.0f} %")
    head = (
        f"{rig.title}: fused costmap (OccupancyGrid data, odom frame): green 0 .. orange 50, "
        "dark red lethal 100, grey unknown -1; blue: robot"
    )
    notes = [rig.caveat] if rig.caveat else []
    if not rig.trajectory:
        notes.append("no trajectory: the pose is a stand-in (odom = the frame's vehicle frame)")
    titled_layout(fig, "\n".join([head, *notes]))
    save_small(fig, path)


def run_rig(rig: RigData, args: argparse.Namespace, repo: Path) -> dict[str, Any]:
    """Every figure and picture of one rig."""
    out = args.out
    log = import_rig(rig, args.data, out / "logs", repo)
    judged = cameras_with_depth(log)
    models = {"demo": args.run}
    if rig.trajectory:
        print(f"{rig.key}: training on the rig log", flush=True)
        models["self-trained"] = self_train(log, out / "train" / rig.key)
    result: dict[str, Any] = {"log": str(log), "cameras_scored": judged, "models": {}}
    maps: dict[str, RigOutput] = {}
    cover: dict[str, float] = {}
    names = Rig.open(log).names
    preds: dict[str, dict[str, Any]] = {}
    for label, run in models.items():
        print(f"{rig.key}: {label} model", flush=True)
        per = score(run, log, out / "eval" / f"{rig.key}-{label}", judged)
        predictor = Predictor.from_checkpoint(run)
        fused, depth_of = fuse(predictor, log, None)
        maps[f"{label}, all cameras"] = fused
        if label == "demo":
            front, _ = fuse(predictor, log, [names[0]])
            maps = {f"demo, {names[0]} only": front, **maps}
        preds[label] = _predictions(predictor, log)
        result["models"][label] = {"cameras": per}
        result["depth"] = depth_of
    camera_grid(rig, log, preds, args.images / f"real-rig-{rig.key}.png")
    for label, m in maps.items():
        cover[label] = round(coverage(m), 4)
    # The LiDAR depth bounds what a camera adds; the flat ground the runtime uses
    # without depth shows the cameras' own reach.
    flat = Predictor.from_checkpoint(args.run)
    result["coverage_within_10m"] = {
        **cover,
        f"demo, {names[0]} only, flat ground": round(
            coverage(fuse(flat, log, [names[0]], lidar=False)[0]), 4
        ),
        "demo, all cameras, flat ground": round(coverage(fuse(flat, log, None, False)[0]), 4),
    }
    vehicle = Rig.open(log)[names[0]].meta.vehicle
    bev_picture(rig, maps, vehicle, cover, args.images / f"real-rig-{rig.key}-bev.png")
    result["caveat"] = rig.caveat
    return result


def _predictions(predictor: Predictor, log: Path) -> dict[str, Any]:
    """Each camera's prediction on its frame."""
    r = Rig.open(log)
    preds = predictor([r[n].load_image(0) for n in r.names])
    return dict(zip(r.names, preds, strict=True))


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _num(v: Any) -> str:
    return "-" if v is None else f"{v:.3f}"


def tables(results: dict[str, Any]) -> str:
    """The per-camera table and the coverage table in Markdown."""
    lines = [
        "| rig | camera | ground / obstacle px | row ref. AUROC | model | AUROC "
        "| ground at cost >= 0.5 | obstacles at cost >= 0.5 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, res in results.items():
        for label, m in res["models"].items():
            for cam, f in m["cameras"].items():
                px = f"{f['ground_pixels']} / {f['obstacle_pixels']}"
                lines.append(
                    f"| {key} | {cam} | {px} | {_num(f['row_reference_auroc'])} | {label} "
                    f"| {_num(f['auroc'])} | {_pct(f['ground_high'])} "
                    f"| {_pct(f['obstacle_high'])} |"
                )
    lines += ["", "| rig | map | cells within 10 m known |", "|---|---|---|"]
    for key, res in results.items():
        for label, c in res["coverage_within_10m"].items():
            lines.append(f"| {key} | {label} | {_pct(c)} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    repo = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="work folder (logs, runs, results)")
    ap.add_argument("--data", type=Path, default=repo.parent / "shared/data", help="data folder")
    ap.add_argument("--run", type=Path, default=repo / "demo-out/run", help="the demo model")
    ap.add_argument("--images", type=Path, default=repo / "docs/images", help="picture folder")
    ap.add_argument("--rigs", nargs="*", default=[r.key for r in RIGS], help="rigs to run")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {r.key: run_rig(r, args, repo) for r in RIGS if r.key in args.rigs}
    atomic_write_text(args.out / "results.json", json.dumps(results, indent=2))
    text = tables(results)
    atomic_write_text(args.out / "tables.md", text)
    print(text)


if __name__ == "__main__":
    main()
