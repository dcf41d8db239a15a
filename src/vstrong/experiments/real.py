"""``vstrong experiment real``: every stage measured on real labelled frames.

The synthetic worlds are a test harness; users train on real drives. This experiment
reads real frames from a folder (their licences keep them out of the repository) and,
for each frame in the RELLIS-3D example layout (one camera image, its label-id image, the
LiDAR scan of the same index, ``camera_info.txt``, ``transforms.yaml`` and a KITTI pose
file with a future path through the frame), reports:

- label quality against the human labels: trajectory-mask and proposer-mask precision /
  coverage, and the proposer's traversable area over the trajectory's;
- pixel AUROC / AP of V-STRONG trained on that frame alone (a one-frame log, many epochs),
  for each mask weight (the paper's mask ablation: w = 0, 0.05, 1);
- AUROC / AP of models trained elsewhere (``--checkpoints``, e.g. the demo's synthetic
  model) on the same frame;
- the trivial reference "lower in the image = more drivable" (row index as the score).

Metrics are computed at the label image's full resolution, sky and void ignored, as the
RELLIS-3D ontology's default split says (traversable = dirt, grass, asphalt, concrete,
puddle, mud). Every stage is cached in the output folder, so a rerun only redoes what
changed.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vstrong.evaluation.stages import train_stage
from vstrong.experiments.checks import check_positive, check_train
from vstrong.labels import ensure_labels, label_quality
from vstrong.logs import Log
from vstrong.logs.errors import LogError
from vstrong.logs.imageio import read_label, read_rgb
from vstrong.training import TrainConfig
from vstrong.utils.atomic import atomic_write_bytes, atomic_write_text
from vstrong.utils.errors import ConfigError, UserError
from vstrong.utils.hashing import file_digest
from vstrong.utils.plain import to_plain
from vstrong.utils.stages import Stage

POSE_FILES = ("poses_future_path.txt", "poses.txt")


class RealDataError(LogError):
    """A real-frame folder is not in the expected layout."""


@dataclass
class RealConfig:
    """What the real-frame experiment measures (defaults: the paper's training settings,
    with many epochs because the log has one frame)."""

    frames: tuple[str, ...] = ("rellis3d-example",)
    """Frame folders in the RELLIS-3D example layout, relative to the data folder (or
    absolute)."""
    resize: tuple[int, int] = (640, 400)
    """Log resolution (width, height) the frames are imported at."""
    horizon_m: float = 20.0
    """Footprint horizon, metres of future path."""
    epochs: int = 150
    """Training epochs over the one-frame log (one step per epoch)."""
    mask_weights: tuple[float, ...] = (0.0, 0.05, 1.0)
    """The mask ablation: w/o mask, with mask (paper default), solely mask."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds per mask weight; a model's AUROC / AP are the mean over them. On a
    one-frame log the seed moves AUROC by more than most settings do (0.86-0.91 for the
    same labels), so one seed ranks nothing."""
    checkpoints: tuple[Path, ...] = ()
    """Run folders of models trained elsewhere (e.g. ``demo-out/run``) to score as well."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Everything else of training (model, labels, optimiser); epochs, mask weight and the
    footprint horizon are set from the fields above."""

    def check(self) -> None:
        """Refuse values that cannot work before any frame is imported, naming the
        ``--config.*`` flag (a 0x0 import size used to fail inside the camera model)."""
        w_h = self.resize
        if (
            not (len(w_h) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in w_h))
            or min(w_h) < 16
        ):
            raise ConfigError(
                f"--config.resize {' '.join(map(str, w_h))}: WIDTH HEIGHT must be two "
                "integers of at least 16 pixels"
            )
        check_positive(self.horizon_m, "--config.horizon-m", "a positive number of metres")
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1:
            raise ConfigError(f"--config.epochs must be a positive integer, got {self.epochs!r}")
        for w in self.mask_weights:
            if not (isinstance(w, int | float) and 0.0 <= w <= 1.0):
                raise ConfigError(f"--config.mask-weights must each be in [0, 1], got {w!r}")
        # The training every mask weight runs, with the fields above set in it.
        check_train(_train_config(self, (*self.mask_weights, 0.05)[0]), "--config.train")


@dataclass
class FrameFiles:
    """The files of one real frame in the RELLIS-3D example layout."""

    name: str
    image: Path
    label: Path
    scan: Path
    poses: Path
    camera_info: Path
    transforms: Path
    index: int


def find_frame_files(folder: Path) -> FrameFiles:
    """The files of a RELLIS-3D example folder (``frameNNNNNN-S_MS.jpg`` + ``.png``,
    ``NNNNNN.bin``, ``camera_info.txt``, ``transforms.yaml``, a KITTI pose file)."""
    if not folder.is_dir():
        raise RealDataError(folder, "real-frame folder does not exist")
    images = sorted(folder.glob("frame*.jpg")) + sorted(folder.glob("frame*.png"))
    images = [p for p in images if re.match(r"frame\d+-\d+_\d+\.(jpg|png)$", p.name)]
    jpgs = [p for p in images if p.suffix == ".jpg"]
    if not jpgs:
        raise RealDataError(folder, "no camera image frameNNNNNN-SECONDS_MILLIS.jpg")
    image = jpgs[0]
    label = image.with_suffix(".png")
    index = int(re.match(r"frame(\d+)-", image.name).group(1))  # type: ignore[union-attr]
    scan = folder / f"{index:06d}.bin"
    poses = next((folder / n for n in POSE_FILES if (folder / n).is_file()), None)
    for path, what in (
        (label, "label-id image"),
        (scan, "LiDAR scan"),
        (folder / "camera_info.txt", "camera_info.txt"),
        (folder / "transforms.yaml", "transforms.yaml"),
    ):
        if not path.is_file():
            raise RealDataError(path, f"{what} is missing")
    if poses is None:
        raise RealDataError(folder, f"no pose file ({' or '.join(POSE_FILES)})")
    return FrameFiles(
        folder.name,
        image,
        label,
        scan,
        poses,
        folder / "camera_info.txt",
        folder / "transforms.yaml",
        index,
    )


def frame_log_stage(files: FrameFiles, work: Path, resize: tuple[int, int]) -> Stage:
    """The one-frame log of ``files`` as a stage keyed by the bytes of every input file
    and the import size (an edited pose file or label is a different log)."""
    inputs = {
        "stage": "real-frame-log",
        "files": {
            k: file_digest(getattr(files, k))
            for k in ("image", "label", "scan", "poses", "camera_info", "transforms")
        },
        "index": files.index,
        "resize": list(resize),
    }
    return Stage(work / "log", inputs, outputs=("log.yaml",))


def import_frame(files: FrameFiles, work: Path, resize: tuple[int, int]) -> tuple[Log, Stage]:
    """A one-frame vstrong log of ``files`` (built once, reused while its inputs match)
    and its stage (whose key the runs trained on it are keyed by)."""
    stage = frame_log_stage(files, work, resize)
    stage.ensure(lambda: _import_frame(files, work, stage.folder, resize))
    return Log.open(stage.folder), stage


def _import_frame(files: FrameFiles, work: Path, log_dir: Path, resize: tuple[int, int]) -> None:
    from vstrong.logs.rellis3d import Rellis3DConfig, import_rellis3d

    root = work / "rellis"
    seq = root / "00000"
    if root.exists():
        shutil.rmtree(root)
    for sub, src in (
        ("pylon_camera_node", files.image),
        ("pylon_camera_node_label_id", files.label),
        ("os1_cloud_node_kitti_bin", files.scan),
    ):
        (seq / sub).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, seq / sub / src.name)
    shutil.copyfile(files.poses, seq / "poses.txt")
    shutil.copyfile(files.camera_info, seq / "camera_info.txt")
    shutil.copyfile(files.transforms, seq / "transforms.yaml")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scans without an image are expected here
        import_rellis3d(Rellis3DConfig(root=root, resize=resize), log_dir, progress=False)
    shutil.rmtree(root)


def row_reference(shape: tuple[int, int]) -> NDArray[np.float64]:
    """The "lower in the image = more drivable" score: the row index, (H, W)."""
    h, w = shape
    return np.broadcast_to(np.arange(h, dtype=np.float64)[:, None], (h, w))


def score_metrics(
    score: NDArray[np.floating], traversability: NDArray[np.integer]
) -> dict[str, float]:
    """AUROC / AP of a traversability score (high = drivable) against 1 / 0 / -1 labels."""
    from vstrong.evaluation.metrics import pixel_metrics

    m = pixel_metrics(np.asarray(score, dtype=np.float64), traversability)
    return {"auroc": round(float(m.auroc), 4), "ap": round(float(m.ap), 4)}


def _train_config(cfg: RealConfig, mask_weight: float) -> TrainConfig:
    t = cfg.train
    labels = dataclasses.replace(
        t.labels,
        footprint=dataclasses.replace(
            t.labels.footprint, horizon=cfg.horizon_m, horizon_unit="metres"
        ),
    )
    return dataclasses.replace(
        t,
        labels=labels,
        optim=dataclasses.replace(t.optim, epochs=cfg.epochs),
        loss=dataclasses.replace(t.loss, mask_weight=mask_weight),
    )


def _model_scores(run: Path, image: NDArray[np.uint8]) -> NDArray[np.float32]:
    from vstrong.inference.predictor import Predictor

    return Predictor.from_checkpoint(run)(image).score


def evaluate_frame(
    files: FrameFiles, out: Path, cfg: RealConfig, progress: bool = False
) -> dict[str, Any]:
    """Every measurement of one real frame; models and the log are cached under ``out``."""
    from vstrong.training import train

    log, log_stage = import_frame(files, out, cfg.resize)
    image = read_rgb(files.image)
    label_ids = read_label(files.label)
    trav = log.meta.ontology.traversability(label_ids)
    result: dict[str, Any] = {
        "frame": files.name,
        "image": files.image.name,
        "size": list(image.shape[1::-1]),
    }

    label_cfg = _train_config(cfg, cfg.train.loss.mask_weight).labels
    labels = ensure_labels(log, label_cfg, progress=False)
    result["label_quality"] = label_quality(log, labels) if len(labels) else None
    result["reference_rows"] = score_metrics(row_reference(trav.shape), trav)

    scores: dict[str, NDArray[np.float32]] = {}
    models: dict[str, dict[str, Any]] = {}
    for w in cfg.mask_weights:
        key = f"self-supervised w={w:g}"
        per_seed: dict[str, dict[str, float]] = {}
        for seed in cfg.seeds:
            tc = dataclasses.replace(_train_config(cfg, w), seed=seed)
            stage = train_stage(out / f"run-w{w:g}-s{seed}", "vstrong", tc, [log_stage])
            stage.ensure(lambda tc=tc, run=stage.folder: train(tc, [log], run, progress=progress))
            score = _model_scores(stage.folder, image)
            per_seed[str(seed)] = score_metrics(score, trav)
            scores.setdefault(key, score)  # the picture shows the first seed's model
        models[key] = seed_summary(per_seed)
    for ck in cfg.checkpoints:
        key = checkpoint_label(Path(ck), cfg.checkpoints)
        scores[key] = _model_scores(Path(ck), image)
        models[key] = score_metrics(scores[key], trav)
    result["models"] = models
    atomic_write_bytes(out / "scores.png", _picture(image, trav, scores))
    return result


def checkpoint_label(run: Path, runs: tuple[Path, ...]) -> str:
    """How a scored checkpoint is named in the tables: its folder name, with as many
    parent folders as it takes to tell it from the others (``demo-out/run``)."""
    parts = Path(run).parts
    for n in range(1, len(parts) + 1):
        name = "/".join(parts[-n:])
        others = ["/".join(Path(r).parts[-n:]) for r in runs if Path(r) != Path(run)]
        if name not in others:
            return f"checkpoint {name}"
    return f"checkpoint {run}"


def seed_summary(per_seed: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Mean AUROC / AP over seeds, their range, and each seed's figures."""
    out: dict[str, Any] = {}
    for k in ("auroc", "ap"):
        v = [m[k] for m in per_seed.values()]
        out[k] = round(float(np.mean(v)), 4)
        out[f"{k}_min"], out[f"{k}_max"] = round(min(v), 4), round(max(v), 4)
    out["seeds"] = per_seed
    return out


def _picture(
    image: NDArray[np.uint8], trav: NDArray[np.integer], scores: dict[str, NDArray[np.float32]]
) -> bytes:
    """Image, ground truth and each model's score side by side (PNG bytes)."""
    h = 240
    w = round(image.shape[1] * h / image.shape[0])

    def tile(rgb: NDArray[np.uint8], title: str) -> NDArray[np.uint8]:
        t = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA).copy()
        cv2.putText(t, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2)
        return t

    gt = np.zeros((*trav.shape, 3), np.uint8)
    gt[trav == 1] = (40, 200, 40)
    gt[trav == 0] = (200, 40, 40)
    tiles = [tile(image, "image"), tile(gt, "ground truth (green drivable)")]
    for name, s in scores.items():
        v = np.clip((np.asarray(s) + 1) * 127.5, 0, 255).astype(np.uint8)
        rgb = cv2.applyColorMap(v, cv2.COLORMAP_VIRIDIS)[..., ::-1]
        tiles.append(tile(np.ascontiguousarray(rgb), name))
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate([np.concatenate(tiles[i : i + 2], 1) for i in range(0, len(tiles), 2)])
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(grid[..., ::-1]))
    assert ok
    return buf.tobytes()


def tables_markdown(results: list[dict[str, Any]]) -> str:
    """The experiment's tables: label quality and AUROC / AP per frame."""
    lines = [
        "## Label quality against the human labels",
        "",
        "| frame | trajectory precision / coverage | proposer precision / coverage "
        "| proposer area / trajectory area |",
        "|---|---|---|---|",
    ]
    for r in results:
        q = r["label_quality"]
        if q is None:
            lines.append(f"| {r['frame']} | no labels | | |")
            continue
        t, m = q["trajectory_mask"], q["proposer_mask"]
        mp = "no mask" if m is None else f"{m['precision']} / {m['coverage']}"
        lines.append(
            f"| {r['frame']} | {t['precision']} / {t['coverage']} | {mp} | "
            f"{q['mask_over_traj_area']} |"
        )
    lines += [
        "",
        "## Pixel AUROC / AP (sky and void ignored)",
        "",
        "Self-supervised models: the mean over the training seeds, each seed's AUROC in brackets.",
        "",
        "| frame | what | AUROC | AP |",
        "|---|---|---|---|",
    ]
    for r in results:
        ref = r["reference_rows"]
        lines.append(f"| {r['frame']} | reference: row index | {ref['auroc']} | {ref['ap']} |")
        for name, m in r["models"].items():
            seeds = m.get("seeds")
            each = (
                ""
                if not seeds
                else " (" + " / ".join(str(v["auroc"]) for v in seeds.values()) + ")"
            )
            lines.append(f"| {r['frame']} | {name} | {m['auroc']}{each} | {m['ap']} |")
    return "\n".join(lines) + "\n"


def run_real(
    data: Path, out: Path, cfg: RealConfig | None = None, progress: bool = True
) -> dict[str, Any]:
    """Run the experiment on every frame folder of ``cfg.frames`` under ``data``; writes
    ``tables.md``, ``results.json`` and, per frame, ``<frame>/scores.png``.

    Raises:
        RealDataError: a frame folder is missing or incomplete.
    """
    cfg = cfg or RealConfig()
    cfg.check()
    if not cfg.mask_weights and not cfg.checkpoints:
        raise UserError("nothing to score: give mask weights or checkpoints")
    if cfg.mask_weights and not cfg.seeds:
        raise UserError("--config.seeds is empty: give at least one training seed")
    t0 = time.perf_counter()
    results = []
    for name in cfg.frames:
        folder = Path(name) if Path(name).is_absolute() else Path(data) / name
        files = find_frame_files(folder)
        if progress:
            print(
                f"[real] {files.name}: import, labels, "
                f"{len(cfg.mask_weights) * len(cfg.seeds)} trainings",
                flush=True,
            )
        results.append(evaluate_frame(files, Path(out) / files.name, cfg, progress))
    doc = {
        "results": results,
        "config": to_plain(dataclasses.asdict(cfg)),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    atomic_write_text(Path(out) / "results.json", json.dumps(to_plain(doc), indent=2))
    atomic_write_text(Path(out) / "tables.md", tables_markdown(results))
    return doc
