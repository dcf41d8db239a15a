"""``vstrong experiment real``: every stage measured on real labelled frames.

The synthetic worlds are a test harness; users train on real drives. This experiment
reads real frames from a folder (their licences keep them out of the repository). Two
layouts are read (:func:`frame_layout`):

- the RELLIS-3D example layout: one camera image, its label-id image, the LiDAR scan of
  the same index, ``camera_info.txt``, ``transforms.yaml`` and a KITTI pose file with a
  future path through the frame (human labels);
- the monoforce layout: ``images/<sec>_<nsec>_<camera>.png`` of one or more cameras,
  ``calibration/cameras/<camera>.yaml``, ``calibration/transformations.yaml``,
  ``clouds/<sec>_<nsec>.npz`` and ``poses/*.csv``; each camera becomes its own one-frame
  log (frame ``<folder>/<camera>``), imported by the folder importer. No human labels.

For each frame with human labels it reports:

- label quality against the human labels: trajectory-mask and proposer-mask precision /
  coverage, and the proposer's traversable area over the trajectory's;
- pixel AUROC / AP of V-STRONG trained on that frame alone (a one-frame log, many epochs),
  for each mask weight (the paper's mask ablation: w = 0, 0.05, 1);
- AUROC / AP of models trained elsewhere (``--checkpoints``, e.g. the demo's synthetic
  model) on the same frame;
- the trivial reference "lower in the image = more drivable" (row index as the score);
- for every model with an uncertainty (``docs/model.md``, "Uncertainty"): its AUROC for
  the calibrated cost's errors and its mean per class and per group (traversable ground,
  person, bush, other obstacles), and an uncertainty column in ``scores.png``.

Every frame, labelled or not, also gets each model's whole-image mean uncertainty and
its share >= 0.5, and against the frame's geometric truth its mean on ground and on
obstacles and its error AUROC.

Metrics are computed at the label image's full resolution, sky and void ignored, as the
RELLIS-3D ontology's default split says (traversable = dirt, grass, asphalt, concrete,
puddle, mud). Frames without human labels are imported and their footprint labels
computed; what needs human labels is skipped for them, with a note in the results. Every
stage is cached in the output folder, so a rerun only redoes what changed.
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
from vstrong.labels.errors import LabelError
from vstrong.labels.geometric import GeometricTruthConfig
from vstrong.logs import Log, VehicleGeometry
from vstrong.logs.errors import LogError
from vstrong.logs.folder import CLOUD_SUFFIXES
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

    frames: tuple[str, ...] = ()
    """Frame folders relative to the data folder (or absolute), in the RELLIS-3D example
    or the monoforce layout; ``<folder>/<camera>`` picks one camera of a monoforce folder.
    Empty: every folder of the data folder in either layout that has LiDAR."""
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
    geometry: GeometricTruthConfig = field(default_factory=GeometricTruthConfig)
    """The geometric truth every frame is also scored against (``vstrong.labels.geometric``;
    the only truth of a frame without human labels)."""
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
        self.geometry.validate("--config.geometry")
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


@dataclass
class MonoforceFrameFiles:
    """The files of one camera of a folder in the monoforce layout (no human labels)."""

    name: str
    """``<folder>/<camera>``."""
    folder: Path
    camera: str
    """The camera's name in the file names and the calibration (``camera_front``)."""
    image: Path
    camera_info: Path
    transforms: Path
    cloud: Path
    """The LiDAR cloud of the image's stamp."""
    poses: Path | None
    """The pose CSV (None: the folder has none)."""
    label: None = None
    """This layout has no human labels."""


RealFrame = FrameFiles | MonoforceFrameFiles

_MONOFORCE_IMAGE = re.compile(r"^(\d+_\d{9})_(.+)\.(png|jpg|jpeg)$")


def frame_layout(folder: Path) -> str | None:
    """``"rellis3d-example"``, ``"monoforce"`` or None: the layout of a real-frame folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    if any(re.match(r"frame\d+-\d+_\d+\.jpg$", p.name) for p in folder.glob("frame*.jpg")):
        return "rellis3d-example"
    if (folder / "images").is_dir() and (folder / "calibration" / "transformations.yaml").is_file():
        return "monoforce"
    return None


def has_lidar(folder: Path) -> bool:
    """Whether a real-frame folder holds LiDAR: a ``NNNNNN.bin`` scan (RELLIS-3D example)
    or a cloud in ``clouds/`` (monoforce)."""
    layout = frame_layout(folder)
    if layout == "rellis3d-example":
        return any(re.match(r"\d{6}\.bin$", p.name) for p in Path(folder).glob("*.bin"))
    if layout == "monoforce":
        clouds = Path(folder) / "clouds"
        return clouds.is_dir() and any(p.suffix in CLOUD_SUFFIXES for p in clouds.iterdir())
    return False


def discover_frame_folders(data: Path) -> tuple[str, ...]:
    """Names of the folders of ``data`` in a known layout that have LiDAR, sorted."""
    data = Path(data)
    if not data.is_dir():
        raise RealDataError(data, "data folder does not exist")
    return tuple(sorted(p.name for p in data.iterdir() if p.is_dir() and has_lidar(p)))


def find_frames(data: Path, name: str) -> list[RealFrame]:
    """The frames of ``name`` under ``data``: a folder in either layout (every camera of
    a monoforce folder) or ``<monoforce folder>/<camera>``.

    Raises:
        RealDataError: the folder is in neither layout, or incomplete (one line naming it).
    """
    folder = Path(name) if Path(name).is_absolute() else Path(data) / name
    camera = None
    if not folder.is_dir() and frame_layout(folder.parent) == "monoforce":
        folder, camera = folder.parent, folder.name
    layout = frame_layout(folder)
    if layout == "rellis3d-example":
        return [find_frame_files(folder)]
    if layout == "monoforce":
        return list(find_monoforce_frames(folder, camera))
    if not folder.is_dir():
        raise RealDataError(folder, "real-frame folder does not exist")
    raise RealDataError(
        folder,
        "not a real-frame folder: neither the RELLIS-3D example layout (frameNNNNNN-S_MS.jpg "
        "with its label png, NNNNNN.bin, camera_info.txt, transforms.yaml) nor the monoforce "
        "layout (images/, calibration/cameras/, calibration/transformations.yaml, clouds/)",
    )


def find_monoforce_frames(folder: Path, camera: str | None = None) -> list[MonoforceFrameFiles]:
    """One frame per camera of a monoforce-layout folder (only ``camera`` when given): the
    camera's first image, its camera_info, and the cloud of the image's stamp."""
    from vstrong.logs.folder import parse_stamp

    folder = Path(folder)
    images: dict[str, Path] = {}
    for p in sorted((folder / "images").iterdir()):
        m = _MONOFORCE_IMAGE.match(p.name)
        if m and p.is_file():
            images.setdefault(m.group(2), p)
    if camera is not None:
        if camera not in images:
            raise RealDataError(
                folder / "images",
                f"no image of camera {camera!r} (cameras: {', '.join(images) or 'none'})",
            )
        images = {camera: images[camera]}
    if not images:
        raise RealDataError(folder / "images", "no image <sec>_<nsec>_<camera>.png")
    clouds = [
        (parse_stamp(p.name), p)
        for p in sorted((folder / "clouds").glob("*"))
        if p.suffix in CLOUD_SUFFIXES and parse_stamp(p.name) is not None
    ]
    poses = sorted((folder / "poses").glob("*.csv")) if (folder / "poses").is_dir() else []
    frames = []
    for cam, image in images.items():
        info = folder / "calibration" / "cameras" / f"{cam}.yaml"
        if not info.is_file():
            raise RealDataError(info, f"camera_info of {cam} is missing")
        t = parse_stamp(image.name)
        cloud = next((c for tc, c in clouds if abs(tc - t) <= 0.05), None)  # type: ignore[operator]
        if cloud is None:
            raise RealDataError(folder / "clouds", f"no LiDAR cloud within 50 ms of {image.name}")
        frames.append(
            MonoforceFrameFiles(
                f"{folder.name}/{cam}",
                folder,
                cam,
                image,
                info,
                folder / "calibration" / "transformations.yaml",
                cloud,
                poses[0] if poses else None,
            )
        )
    return frames


# The robots of the monoforce recordings, by a word of the folder name (their logs do not
# carry the vehicle): TRADR and MARV as monoforce's robot models (tracks 0.5 m apart;
# MARV's flippers make it 1.33 m long), the Husky as Clearpath's A200 description
# (wheelbase 0.512 m, track 0.571 m, 0.99 x 0.67 m).
MONOFORCE_ROBOTS = {
    "tradr": VehicleGeometry(
        track_width=0.5, wheelbase=0.6, length=1.0, width=0.6, rear_overhang=0.5
    ),
    "husky": VehicleGeometry(
        track_width=0.571, wheelbase=0.512, length=0.99, width=0.67, rear_overhang=0.495
    ),
    "marv": VehicleGeometry(
        track_width=0.5, wheelbase=0.51, length=1.33, width=0.6, rear_overhang=0.665
    ),
}
# Key-frame SLAM poses are about a metre apart (gaps up to 11 s on the TRADR 2022 drive,
# 2.7 m straight): resampled at 2 Hz across gaps up to 12 s, as docs/real-images.md says.
MONOFORCE_MAX_POSE_GAP_S = 12.0
MONOFORCE_RESAMPLE_HZ = 2.0
# The Husky recording's first pose comes 7 s after its image, and the robot stands within
# 2 cm of it for 7 s after: images up to this long before the first pose get it (the log
# and the results say so).
MONOFORCE_HOLD_FIRST_POSE_S = 10.0


def robot_geometry(folder: Path) -> VehicleGeometry:
    """The vehicle of a monoforce folder (by a robot name in the folder's name), else the
    log format's default."""
    words = re.split(r"[^a-z0-9]+", Path(folder).name.lower())
    return next((g for k, g in MONOFORCE_ROBOTS.items() if k in words), VehicleGeometry())


def fit_size(size: tuple[int, int], box: tuple[int, int]) -> tuple[int, int]:
    """The largest (width, height) with the aspect ratio of ``size`` that fits ``box``
    turned to the image's orientation (a portrait 1232x1616 image in a 640x400 box:
    400x525)."""
    w, h = size
    bw, bh = (max(box), min(box)) if w >= h else (min(box), max(box))
    scale = min(bw / w, bh / h)
    return max(1, round(w * scale)), max(1, round(h * scale))


def monoforce_import_config(files: MonoforceFrameFiles, resize: tuple[int, int]) -> Any:
    """The folder importer's settings for one monoforce frame: the camera's image alone,
    undistorted when its model does not fit the log format, the first pose held back when
    the poses start a little after the image, and no trajectory when they miss it."""
    from vstrong.logs.folder import (
        FolderImportConfig,
        FolderImportError,
        parse_stamp,
        read_camera_info_yaml,
        read_extrinsics,
        read_pose_csv,
        read_source_camera,
    )

    try:
        read_camera_info_yaml(files.camera_info)
        undistort = False
    except FolderImportError:
        undistort = True  # the model the log cannot hold (read_source_camera says if not)
    src = read_source_camera(files.camera_info)
    t = float(parse_stamp(files.image.name))  # type: ignore[arg-type]
    hold, no_trajectory = None, files.poses is None
    if files.poses is not None:
        pose_t, _ = read_pose_csv(files.poses)
        no_trajectory = not (pose_t[0] - MONOFORCE_HOLD_FIRST_POSE_S <= t <= pose_t[-1])
        hold = MONOFORCE_HOLD_FIRST_POSE_S if t < pose_t[0] and not no_trajectory else None
    try:
        read_extrinsics(files.transforms, "T_base_link__base_footprint")
        vehicle_key: str | None = "T_base_link__base_footprint"
    except FolderImportError:
        vehicle_key = None  # the ground fit of the cloud sets the height
    return FolderImportConfig(
        images=files.folder / "images",
        image_glob=files.image.name,
        camera_info=files.camera_info,
        extrinsics=files.transforms,
        extrinsics_key=f"T_base_link__{files.camera}",
        poses=files.poses,
        poses_frame="T_base_link__os_sensor",
        clouds=files.cloud.parent,
        lidar_key="T_base_link__os_sensor",
        vehicle_key=vehicle_key,
        vehicle=robot_geometry(files.folder),
        resize=fit_size(src.size, resize),
        max_pose_gap=MONOFORCE_MAX_POSE_GAP_S,
        resample_hz=MONOFORCE_RESAMPLE_HZ,
        max_frames=1,
        hold_first_pose=hold,
        no_trajectory=no_trajectory,
        undistort=undistort,
        name=files.name,
    )


def frame_log_stage(files: RealFrame, work: Path, resize: tuple[int, int]) -> Stage:
    """The one-frame log of ``files`` as a stage keyed by the bytes of every input file
    and the import settings (an edited pose file or label is a different log)."""
    if isinstance(files, MonoforceFrameFiles):
        cfg = monoforce_import_config(files, resize)
        digests = {
            k: file_digest(getattr(files, k))
            for k in ("image", "camera_info", "transforms", "cloud", "poses")
            if getattr(files, k) is not None
        }
        settings = {
            f.name: getattr(cfg, f.name)
            for f in dataclasses.fields(cfg)
            if f.name not in ("images", "camera_info", "extrinsics", "poses", "clouds")
        }
        inputs = {
            "stage": "real-frame-log",
            "layout": "monoforce",
            "files": digests,
            "import": to_plain(settings),
        }
        return Stage(work / "log", inputs, outputs=("log.yaml",))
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


def import_frame(files: RealFrame, work: Path, resize: tuple[int, int]) -> tuple[Log, Stage]:
    """A one-frame vstrong log of ``files`` (built once, reused while its inputs match)
    and its stage (whose key the runs trained on it are keyed by)."""
    stage = frame_log_stage(files, work, resize)
    stage.ensure(lambda: _import_frame(files, work, stage.folder, resize))
    return Log.open(stage.folder), stage


def _import_frame(files: RealFrame, work: Path, log_dir: Path, resize: tuple[int, int]) -> None:
    if isinstance(files, MonoforceFrameFiles):
        from vstrong.logs.folder import import_folder

        with warnings.catch_warnings():
            # What they say (a held first pose, no trajectory) is in log.yaml's source,
            # which frame_notes reads on every run, cached or not.
            warnings.simplefilter("ignore")
            import_folder(monoforce_import_config(files, resize), log_dir, progress=False)
        return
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


def frame_notes(log: Log) -> list[str]:
    """What a frame's footprint rests on or lacks, from its log's ``source``: a first pose
    held back in time (an assumption), no trajectory."""
    src = log.meta.source or {}
    notes = []
    held = src.get("held_first_pose")
    if held:
        notes.append(
            f"the first pose comes {held['seconds']:g} s after the image; the robot is assumed "
            f"to have stood there (it stays within {held['still_radius_m'] * 100:g} cm of it "
            f"for {held['still_after_s']:g} s after): the footprint rests on that assumption"
        )
    if src.get("trajectory") == "none":
        notes.append(src.get("trajectory_note") or "no trajectory: no future path")
    return notes


def _frame_without_labels(
    files: RealFrame, out: Path, cfg: RealConfig, progress: bool
) -> dict[str, Any]:
    """What can be measured on a frame without human labels: the import, its depth
    coverage and the footprint labels (none without a trajectory). Label quality, AUROC
    and the trainings that are only scored against human labels are skipped, with a note
    (a geometric-truth scoring plugs in here)."""
    log, log_stage = import_frame(files, out, cfg.resize)
    notes = frame_notes(log)
    depth = log.load_depth(0)
    image = log.load_image(0)
    # Models trained elsewhere are scored on every frame; this frame's own drive adds a
    # V-STRONG run when its future path projects into the image.
    models: dict[str, list[Path]] = {
        checkpoint_label(Path(ck), cfg.checkpoints): [Path(ck)] for ck in cfg.checkpoints
    }
    result: dict[str, Any] = {
        "frame": files.name,
        "image": files.image.name,
        "size": list(log.meta.camera.size),
        "labels": None,
        "trajectory": (log.meta.source or {}).get("trajectory", "poses"),
        "depth_coverage": round(float(np.isfinite(depth).mean()), 4),
        "label_quality": None,
        "reference_rows": None,
        "models": {},
        "notes": [
            *notes,
            "no human labels: scored against geometric truth only",
        ],
    }
    predict = Predictions()

    def finish() -> dict[str, Any]:
        # Every model's uncertainty on the whole image, whether or not the frame has a
        # geometric truth (a camera without depth has none).
        result["uncertainty"] = {
            name: uncertainty_of({str(i): predict(r, image) for i, r in enumerate(runs)})
            for name, runs in models.items()
        }
        result["geometric"] = geometric_scores(log, image, models, cfg, predict)
        return result

    if result["trajectory"] == "none":
        result["footprint"] = None
        return finish()
    labels = ensure_labels(
        log, _train_config(cfg, cfg.train.loss.mask_weight).labels, progress=False
    )
    fl = labels.get(0) if labels.has(0) else None
    if fl is None:
        # The future path does not project into this camera (a side or rear camera).
        skip = labels.skipped.get(0)
        why = f"{skip.reason}: {skip.detail}" if skip is not None else "no labels"
        result["footprint"] = {"skipped": why}
        return finish()
    result["footprint"] = {
        "traj_mask_share": round(float(fl.traj_mask.mean()), 4),
        "trace_points_visible": int((fl.trace_state == 0).sum()),
        "trace_points_occluded": int((fl.trace_state == 3).sum()),
        "proposer_mask_share": None if fl.mask is None else round(float(fl.mask.mean()), 4),
    }
    if cfg.seeds:
        w = cfg.train.loss.mask_weight
        models[f"self-supervised w={w:g} (this drive)"] = _frame_runs(
            log, log_stage, out, cfg, w, progress
        )
    return finish()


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


def _model_prediction(run: Path, image: NDArray[np.uint8]) -> Any:
    from vstrong.inference.predictor import Predictor

    return Predictor.from_checkpoint(run)(image)


class Predictions:
    """Each model's prediction on an image, made once per frame: the human-label scores,
    the geometric scores and the uncertainty summary read the same one (loading a
    checkpoint and predicting take seconds on a CPU)."""

    def __init__(self) -> None:
        # Keyed by the image's id, with the image kept so that the id is not reused.
        self._cache: dict[tuple[str, int], tuple[NDArray[np.uint8], Any]] = {}

    def __call__(self, run: Path, image: NDArray[np.uint8]) -> Any:
        """The prediction of the run folder ``run`` on the (H, W, 3) ``image``."""
        key = (str(run), id(image))
        if key not in self._cache:
            self._cache[key] = (image, _model_prediction(Path(run), image))
        return self._cache[key][1]


HIGH_COST = 0.5
"""The per-class share reported: pixels with calibrated cost at least this (more likely
not traversable than traversable)."""


def cost_metrics(
    cost: NDArray[np.floating],
    traversability: NDArray[np.integer],
    label_ids: NDArray[np.integer],
    names: dict[int, str],
) -> dict[str, Any]:
    """How the calibrated cost reads against the human labels: ECE (10 bins), lethal
    recall / false-lethal rate at the costmap's ``lethal_probability``, and per class
    the share of its pixels with cost >= 0.5 and its mean cost."""
    from vstrong.costmap import CostmapConfig
    from vstrong.evaluation.metrics import calibration_metrics

    lethal = CostmapConfig().lethal_probability
    m = calibration_metrics(cost, traversability, class_ids=label_ids, lethal_probability=lethal)
    keep = (np.asarray(traversability) >= 0) & np.isfinite(cost)
    high, mean = {}, {}
    for c in m.classes:
        sel = keep & (label_ids == c.id)
        name = names.get(c.id, str(c.id))
        high[name] = round(float(np.mean(cost[sel] >= HIGH_COST)), 4)
        mean[name] = round(float(c.mean_cost), 4)
    return {
        "ece": round(float(m.ece), 4),
        "lethal_recall": round(float(m.lethal_recall), 4),
        "false_lethal_rate": round(float(m.false_lethal_rate), 4),
        "class_cost_ge_0p5": high,
        "class_mean_cost": mean,
    }


HIGH_UNCERTAINTY = 0.5
"""The share reported: pixels with uncertainty at least this (``vstrong evaluate``'s and
the costmap policies' threshold)."""

UNCERTAINTY_GROUPS = ("ground", "person", "bush", "other obstacle")
"""The human-label groups the uncertainty is averaged over: the traversable classes, the
classes named ``person`` and ``bush``, and every other non-traversable class (trees,
fences, objects, ...)."""


def label_groups(
    trav: NDArray[np.integer], label_ids: NDArray[np.integer], names: dict[int, str]
) -> dict[str, NDArray[np.bool_]]:
    """(H, W) masks of the :data:`UNCERTAINTY_GROUPS` the frame has (judged pixels only;
    a group without a pixel is left out), from the traversability ``trav`` 1 / 0 / -1,
    the class ids and their names."""
    ids = np.asarray(label_ids)

    def named(name: str) -> NDArray[np.bool_]:
        return np.isin(ids, [i for i, n in names.items() if n == name]) & (trav == 0)

    person, bush = named("person"), named("bush")
    masks = {
        "ground": trav == 1,
        "person": person,
        "bush": bush,
        "other obstacle": (trav == 0) & ~person & ~bush,
    }
    return {k: m for k, m in masks.items() if m.any()}


def uncertainty_summary(uncertainty: NDArray[np.floating]) -> dict[str, float]:
    """The whole image's mean (H, W) uncertainty and its share at >= 0.5 (finite pixels;
    no truth needed)."""
    u = np.asarray(uncertainty, dtype=np.float64)
    u = u[np.isfinite(u)]
    if not u.size:
        return {"mean": float("nan"), "ge_0p5": float("nan")}
    return {
        "mean": round(float(u.mean()), 4),
        "ge_0p5": round(float(np.mean(u >= HIGH_UNCERTAINTY)), 4),
    }


def uncertainty_metrics(
    uncertainty: NDArray[np.floating],
    cost: NDArray[np.floating],
    trav: NDArray[np.integer],
    label_ids: NDArray[np.integer],
    names: dict[int, str],
    groups: bool = True,
) -> dict[str, Any]:
    """How the (H, W) uncertainty reads against a truth ``trav`` 1 / 0 / -1: the AUROC
    with which it finds the calibrated cost's errors (a cost on the wrong side of 0.5, as
    ``vstrong evaluate`` reports it; None without an error or without a right pixel), the
    share of judged pixels that are errors, the mean uncertainty per class and, with
    ``groups``, the mean and the share >= 0.5 per :func:`label_groups` group."""
    from vstrong.evaluation.evaluate import UncertaintyScores

    u = np.asarray(uncertainty, dtype=np.float64)
    judged = (trav >= 0) & np.isfinite(u) & np.isfinite(cost)
    scores = UncertaintyScores()
    scores.update(u, cost, trav, judged, None)
    auroc = scores.to_dict(None)["uncertainty_error_auroc"] if judged.any() else None
    wrong = ((cost >= 0.5) & (trav == 1)) | ((cost < 0.5) & (trav == 0))
    out: dict[str, Any] = {
        "uncertainty_error_auroc": (
            None if auroc is None or not np.isfinite(auroc) else round(float(auroc), 4)
        ),
        "uncertainty_error_share": (
            round(float(wrong[judged].mean()), 4) if judged.any() else None
        ),
        "class_mean_uncertainty": {
            names.get(c, str(c)): round(float(u[judged & (label_ids == c)].mean()), 4)
            for c in np.unique(np.asarray(label_ids)[judged]).tolist()
        },
    }
    if groups:
        masks = {k: m & judged for k, m in label_groups(trav, label_ids, names).items()}
        masks = {k: m for k, m in masks.items() if m.any()}
        out["uncertainty_groups"] = {k: round(float(u[m].mean()), 4) for k, m in masks.items()}
        out["uncertainty_group_ge_0p5"] = {
            k: round(float(np.mean(u[m] >= HIGH_UNCERTAINTY)), 4) for k, m in masks.items()
        }
    return out


def _prediction_metrics(
    pred: Any,
    trav: NDArray[np.integer],
    label_ids: NDArray[np.integer],
    names: dict[int, str],
    groups: bool = True,
) -> dict[str, Any]:
    """Score, cost and (for a model with one) uncertainty figures of one prediction."""
    out = {**score_metrics(pred.score, trav), **cost_metrics(pred.cost, trav, label_ids, names)}
    u = getattr(pred, "uncertainty", None)
    if u is not None:
        out.update(uncertainty_metrics(u, pred.cost, trav, label_ids, names, groups))
    return out


def uncertainty_of(preds: dict[str, Any]) -> dict[str, Any] | None:
    """:func:`uncertainty_summary` of a model's predictions on one image, by seed (more
    than one: the mean over them, each seed's figures under ``seeds``); None for a model
    without an uncertainty."""
    us = {k: getattr(p, "uncertainty", None) for k, p in preds.items()}
    if not us or any(u is None for u in us.values()):
        return None
    per = {k: uncertainty_summary(u) for k, u in us.items()}
    if len(per) == 1:
        return next(iter(per.values()))
    out: dict[str, Any] = {k: _mean([s[k] for s in per.values()]) for k in ("mean", "ge_0p5")}
    out["seeds"] = per
    return out


def _mean(values: list[Any]) -> float | None:
    """The mean of the finite values, rounded; None when none is (an AUROC a seed could
    not compute is left out, not averaged in)."""
    v = [float(x) for x in values if x is not None and np.isfinite(x)]
    return round(float(np.mean(v)), 4) if v else None


def _frame_runs(
    log: Log, log_stage: Stage, out: Path, cfg: RealConfig, w: float, progress: bool
) -> list[Path]:
    """V-STRONG trained on the frame's own drive with mask weight ``w``, one run per seed
    (cached stages)."""
    from vstrong.training import train

    runs = []
    for seed in cfg.seeds:
        tc = dataclasses.replace(_train_config(cfg, w), seed=seed)
        stage = train_stage(out / f"run-w{w:g}-s{seed}", "vstrong", tc, [log_stage])
        stage.ensure(lambda tc=tc, run=stage.folder: train(tc, [log], run, progress=progress))
        runs.append(stage.folder)
    return runs


GEOMETRIC_NAMES = {0: "obstacle", 1: "ground"}
"""Class names of the geometric truth in the cost tables (traversability 0 / 1)."""


def geometric_scores(
    log: Log,
    image: NDArray[np.uint8],
    models: dict[str, list[Path]],
    cfg: RealConfig,
    predict: Predictions | None = None,
) -> dict[str, Any]:
    """Every model (and the row reference) scored against frame 0's geometric truth:
    AUROC / AP of the score, ECE and lethal rates of the calibrated cost, and for a model
    with an uncertainty its error AUROC and its mean on ground and on obstacles
    (self-supervised runs: the mean over their seeds). A frame whose truth cannot be made
    says why. ``predict`` shares the predictions with the caller."""
    predict = predict or Predictions()
    from vstrong.evaluation.evaluate import geometric_traversability

    truth = geometric_traversability(log, 0, cfg.geometry)
    if isinstance(truth, str):
        return {"skipped": truth}
    judged = truth >= 0
    out: dict[str, Any] = {
        "ground_pixels": int((truth == 1).sum()),
        "obstacle_pixels": int((truth == 0).sum()),
        "ignored_share": round(float(1.0 - judged.mean()), 4),
        "reference_rows": score_metrics(row_reference(truth.shape), truth),
        "models": {},
    }
    if (truth == 1).sum() == 0 or (truth == 0).sum() == 0:
        out["models"] = {}
        out["note"] = "the truth holds only one class here: AUROC is undefined"
        return out
    ids = np.where(judged, truth, 0).astype(np.int64)
    for name, runs in models.items():
        per = {
            str(i): _prediction_metrics(predict(r, image), truth, ids, GEOMETRIC_NAMES, False)
            for i, r in enumerate(runs)
        }
        out["models"][name] = seed_summary(per) if len(runs) > 1 else per["0"]
    return out


def evaluate_frame(
    files: RealFrame, out: Path, cfg: RealConfig, progress: bool = False
) -> dict[str, Any]:
    """Every measurement of one real frame; models and the log are cached under ``out``.
    A frame without human labels gets what needs none (:func:`_frame_without_labels`)."""

    if files.label is None:
        return _frame_without_labels(files, out, cfg, progress)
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
    uncertainties: dict[str, NDArray[np.float32] | None] = {}
    models: dict[str, dict[str, Any]] = {}
    names = {c.id: c.name for c in log.meta.ontology.classes}
    scored: dict[str, list[Path]] = {}
    summary: dict[str, dict[str, Any] | None] = {}
    for w in cfg.mask_weights:
        key = f"self-supervised w={w:g}"
        runs = _frame_runs(log, log_stage, out, cfg, w, progress)
        preds = {
            str(seed): _model_prediction(run, image)
            for seed, run in zip(cfg.seeds, runs, strict=True)
        }
        if not preds:
            continue  # no seed: nothing trained
        per_seed = {k: _prediction_metrics(p, trav, label_ids, names) for k, p in preds.items()}
        first = next(iter(preds.values()))  # the picture shows the first seed's model
        scores[key], uncertainties[key] = first.score, first.uncertainty
        models[key] = seed_summary(per_seed)
        summary[key] = uncertainty_of(preds)
        scored[key] = runs
    for ck in cfg.checkpoints:
        key = checkpoint_label(Path(ck), cfg.checkpoints)
        pred = _model_prediction(Path(ck), image)
        scores[key], uncertainties[key] = pred.score, pred.uncertainty
        models[key] = _prediction_metrics(pred, trav, label_ids, names)
        summary[key] = uncertainty_of({"0": pred})
        scored[key] = [Path(ck)]
    result["models"] = models
    result["uncertainty"] = summary
    # The geometric truth is made at the log's resolution: score the log's image.
    result["geometric"] = geometric_scores(log, log.load_image(0), scored, cfg)
    log_ids = log.load_label(0)  # the human labels at the log's (the truth's) resolution
    assert log_ids is not None  # imported with the frame's label image
    log_trav = log.meta.ontology.traversability(log_ids)
    result["geometric_vs_labels"] = geometric_agreement(log, log_ids, log_trav, names, cfg)
    atomic_write_bytes(out / "scores.png", _picture(image, trav, scores, uncertainties))
    return result


def geometric_agreement(
    log: Log,
    label_ids: NDArray[np.integer],
    trav: NDArray[np.integer],
    names: dict[int, str],
    cfg: RealConfig,
) -> dict[str, Any] | None:
    """How far frame 0's geometric truth agrees with its human labels: overall, and per
    human class the share of its pixels the truth calls ground, obstacle or ignores."""
    from vstrong.labels.geometric import GROUND, OBSTACLE, frame_geometric_truth, truth_agreement

    try:
        label = frame_geometric_truth(log, 0, cfg.geometry).label
    except LabelError:
        return None
    a = truth_agreement(label, trav)
    per: dict[str, dict[str, float]] = {}
    judged = trav >= 0
    for cid in np.unique(label_ids[judged]).tolist():
        sel = judged & (label_ids == cid)
        per[names.get(cid, str(cid))] = {
            "pixels": int(sel.sum()),
            "ground": round(float((label[sel] == GROUND).mean()), 4),
            "obstacle": round(float((label[sel] == OBSTACLE).mean()), 4),
        }
    return {
        "agreement": round(a.agreement, 4),
        "ground_precision": round(a.ground_precision, 4),
        "obstacle_precision": round(a.obstacle_precision, 4),
        "ignored_share": round(a.ignored_share, 4),
        "classes": per,
    }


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


def seed_summary(per_seed: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean AUROC / AP over seeds, their range, and each seed's figures; the mean ECE,
    lethal rates, per-class shares and uncertainty figures too when the seeds report
    them."""
    out: dict[str, Any] = {}
    for k in ("auroc", "ap"):
        v = [m[k] for m in per_seed.values()]
        out[k] = round(float(np.mean(v)), 4)
        out[f"{k}_min"], out[f"{k}_max"] = round(min(v), 4), round(max(v), 4)
    first = next(iter(per_seed.values()), {})
    for k in ("ece", "lethal_recall", "false_lethal_rate"):
        if k in first:
            out[k] = round(float(np.mean([m[k] for m in per_seed.values()])), 4)
    for k in ("class_cost_ge_0p5", "class_mean_cost"):
        if k in first:
            classes = first[k]
            out[k] = {
                c: round(float(np.mean([m[k].get(c, np.nan) for m in per_seed.values()])), 4)
                for c in classes
            }
    for k in ("uncertainty_error_auroc", "uncertainty_error_share"):
        if k in first:
            out[k] = _mean([m.get(k) for m in per_seed.values()])
    for k in ("class_mean_uncertainty", "uncertainty_groups", "uncertainty_group_ge_0p5"):
        if k in first:
            out[k] = {c: _mean([m[k].get(c) for m in per_seed.values()]) for c in first[k]}
    out["seeds"] = per_seed
    return out


def _picture(
    image: NDArray[np.uint8],
    trav: NDArray[np.integer],
    scores: dict[str, NDArray[np.float32]],
    uncertainties: dict[str, NDArray[np.float32] | None] | None = None,
) -> bytes:
    """Image, ground truth and each model's score (PNG bytes). Two tiles a row: with no
    uncertainty, the image and the truth, then the scores two by two; when a model has an
    uncertainty, each model is a row of its score and its uncertainty
    (:func:`vstrong.inference.files.uncertainty_overlay`: black familiar, light yellow
    unfamiliar; the score's tile on its left names the model), a model without one a
    blank tile saying so. Every map is (H, W) like
    ``trav``; ``image`` (H, W, 3) RGB."""
    from vstrong.inference.files import uncertainty_overlay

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
    uncertainties = uncertainties or {}
    with_uncertainty = any(uncertainties.get(n) is not None for n in scores)
    for name, s in scores.items():
        v = np.clip((np.asarray(s) + 1) * 127.5, 0, 255).astype(np.uint8)
        rgb = cv2.applyColorMap(v, cv2.COLORMAP_VIRIDIS)[..., ::-1]
        tiles.append(tile(np.ascontiguousarray(rgb), name))
        if not with_uncertainty:
            continue
        u = uncertainties.get(name)
        if u is None:
            tiles.append(tile(np.zeros_like(image), "no uncertainty"))
        else:
            mean = float(np.nanmean(u)) if np.isfinite(u).any() else float("nan")
            # The row's score tile names the model; the title must fit a 240 px tile.
            tiles.append(tile(uncertainty_overlay(image, u), f"uncertainty (mean {mean:.2f})"))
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
        if ref is None:
            continue  # no human labels: listed in the table below
        lines.append(f"| {r['frame']} | reference: row index | {ref['auroc']} | {ref['ap']} |")
        for name, m in r["models"].items():
            seeds = m.get("seeds")
            each = (
                ""
                if not seeds
                else " (" + " / ".join(str(v["auroc"]) for v in seeds.values()) + ")"
            )
            lines.append(f"| {r['frame']} | {name} | {m['auroc']}{each} | {m['ap']} |")
    tables = (
        _cost_table(results)
        + _geometric_tables(results)
        + _uncertainty_tables(results)
        + _unlabelled_table(results)
    )
    return "\n".join(lines + tables) + "\n"


def _geometric_tables(results: list[dict[str, Any]]) -> list[str]:
    """Every frame scored against its geometric truth, and on labelled frames how far
    that truth agrees with the human labels."""
    lines = [
        "",
        "## Scored against geometric truth (every frame with LiDAR)",
        "",
        "Ground within ground_tol of the local ground surface = traversable, obstacles "
        "standing obstacle_height above it = not; the rest ignored. AUROC / AP of the score, "
        "ECE and lethal recall / false-lethal rate of the calibrated cost (self-supervised "
        "runs: mean over seeds).",
        "",
        "| frame | what | AUROC | AP | ECE | lethal recall | false lethal |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        g = r.get("geometric")
        if not g or "skipped" in g:
            why = "no geometric truth" if not g else f"skipped: {g['skipped']}"
            lines.append(f"| {r['frame']} | {why} | | | | | |")
            continue
        ref = g["reference_rows"]
        lines.append(
            f"| {r['frame']} | reference: row index (ignored {g['ignored_share']}) | "
            f"{ref['auroc']} | {ref['ap']} | | | |"
        )
        for name, m in g["models"].items():
            lines.append(
                f"| {r['frame']} | {name} | {m['auroc']} | {m['ap']} | {m['ece']} | "
                f"{m['lethal_recall']} | {m['false_lethal_rate']} |"
            )
    for r in results:
        a = r.get("geometric_vs_labels")
        if not a:
            continue
        lines += [
            "",
            f"### Geometric truth against the human labels: {r['frame']}",
            "",
            f"Agreement {a['agreement']} of the pixels it judges (ground -> traversable "
            f"{a['ground_precision']}, obstacle -> not traversable {a['obstacle_precision']}); "
            f"it ignores {a['ignored_share']} of the labelled pixels.",
            "",
            "| human class | pixels | ground | obstacle | ignored |",
            "|---|---|---|---|---|",
        ]
        for name, c in a["classes"].items():
            ign = round(1.0 - c["ground"] - c["obstacle"], 4)
            lines.append(f"| {name} | {c['pixels']} | {c['ground']} | {c['obstacle']} | {ign} |")
    return lines


def _cost_table(results: list[dict[str, Any]]) -> list[str]:
    """The calibrated costs against the human labels: ECE, lethal rates, and per class
    the share of pixels at cost >= 0.5."""
    lines = [
        "",
        "## Calibrated cost against the human labels",
        "",
        "ECE over 10 bins (cost read as P(not traversable)); lethal recall / false-lethal "
        "rate at the costmap's lethal_probability; per class the share of its pixels with "
        "cost >= 0.5 (self-supervised models: mean over seeds).",
        "",
        "| frame | what | ECE | lethal recall | false lethal | class: share cost >= 0.5 |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        for name, m in (r.get("models") or {}).items():
            if "ece" not in m:
                continue
            shares = ", ".join(f"{c} {v:.2f}" for c, v in m["class_cost_ge_0p5"].items())
            lines.append(
                f"| {r['frame']} | {name} | {m['ece']} | {m['lethal_recall']} | "
                f"{m['false_lethal_rate']} | {shares} |"
            )
    return lines


def _fmt(v: Any) -> str:
    """A table cell: the value, or a dash for a figure that could not be computed."""
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else str(v)


def _uncertainty_tables(results: list[dict[str, Any]]) -> list[str]:
    """The uncertainty of every model that has one: on every frame its whole-image mean
    and share >= 0.5 and, where the frame has a geometric truth, its mean on ground and on
    obstacles and its error AUROC; on labelled frames the same against the human labels,
    per group. None when no model has an uncertainty."""
    rows = [
        (r, name, u)
        for r in results
        for name, u in (r.get("uncertainty") or {}).items()
        if u is not None
    ]
    if not rows:
        return []
    lines = [
        "",
        "## Uncertainty",
        "",
        'Models with a feature memory (`docs/model.md`, "Uncertainty"; self-supervised '
        "models: mean over seeds). Whole image: the mean uncertainty and the share of pixels "
        "at >= 0.5, on the image the frame is scored at (a labelled frame's camera image at "
        "full resolution, else the imported log's image); the geometric columns are on the "
        "log's image. Error AUROC: how well the uncertainty finds the pixels whose calibrated "
        "cost is on the wrong side of 0.5 for the truth (0.5 = no better than chance; the "
        "share of such pixels in brackets).",
        "",
        "| frame | what | mean | share >= 0.5 | geometric ground | geometric obstacle "
        "| error AUROC (geometric) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r, name, u in rows:
        g = ((r.get("geometric") or {}).get("models") or {}).get(name) or {}
        cls = g.get("class_mean_uncertainty") or {}
        err = (
            f"{_fmt(g.get('uncertainty_error_auroc'))} ({_fmt(g.get('uncertainty_error_share'))})"
            if "uncertainty_error_auroc" in g
            else "no geometric truth"
        )
        lines.append(
            f"| {r['frame']} | {name} | {_fmt(u['mean'])} | {_fmt(u['ge_0p5'])} | "
            f"{_fmt(cls.get('ground'))} | {_fmt(cls.get('obstacle'))} | {err} |"
        )
    labelled = [
        (r, name, m)
        for r in results
        for name, m in (r.get("models") or {}).items()
        if "uncertainty_groups" in m
    ]
    if labelled:
        lines += [
            "",
            "### Uncertainty against the human labels",
            "",
            "Mean uncertainty per group (share >= 0.5 in brackets): ground = the traversable "
            "classes, person, bush, other obstacle = every other non-traversable class "
            "(trees, fences, objects, ...); a group the frame lacks is a dash.",
            "",
            "| frame | what | error AUROC (errors) | " + " | ".join(UNCERTAINTY_GROUPS) + " |",
            "|---|---|---|" + "---|" * len(UNCERTAINTY_GROUPS),
        ]
        for r, name, m in labelled:
            means, high = m["uncertainty_groups"], m["uncertainty_group_ge_0p5"]
            cells = [
                f"{_fmt(means[k])} ({_fmt(high[k])})" if k in means else "—"
                for k in UNCERTAINTY_GROUPS
            ]
            lines.append(
                f"| {r['frame']} | {name} | {_fmt(m['uncertainty_error_auroc'])} "
                f"({_fmt(m['uncertainty_error_share'])}) | " + " | ".join(cells) + " |"
            )
    return lines


def _unlabelled_table(results: list[dict[str, Any]]) -> list[str]:
    """Lines of the table of frames without human labels (none when every frame has
    them): trajectory, depth coverage, footprint, and the notes."""
    rows = [r for r in results if r.get("labels", True) is None]
    if not rows:
        return []
    lines = [
        "",
        "## Frames without human labels (scored against geometric truth only)",
        "",
        "| frame | trajectory | depth coverage | trajectory mask share | trace points "
        "visible / occluded | notes |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        fp = r.get("footprint")
        if fp is None or "skipped" in fp:
            mask, pts = ("none", "") if fp is None else (fp["skipped"].split(":")[0], "")
        else:
            mask = fp["traj_mask_share"]
            pts = f"{fp['trace_points_visible']} / {fp['trace_points_occluded']}"
        notes = "; ".join(n.split(". ")[0] for n in r.get("notes", [])[:-1])
        lines.append(
            f"| {r['frame']} | {r['trajectory']} | {r['depth_coverage']} | {mask} | {pts} "
            f"| {notes} |"
        )
    return lines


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
    frames = [
        f for name in cfg.frames or discover_frame_folders(data) for f in find_frames(data, name)
    ]
    if not frames:
        raise RealDataError(Path(data), "no real-frame folder with LiDAR in the data folder")
    for files in frames:
        if progress:
            what = (
                f"{len(cfg.mask_weights) * len(cfg.seeds)} trainings"
                if files.label is not None
                else "no human labels: nothing scored"
            )
            print(f"[real] {files.name}: import, labels, {what}", flush=True)
        results.append(evaluate_frame(files, Path(out) / files.name, cfg, progress))
    doc = {
        "results": results,
        "config": to_plain(dataclasses.asdict(cfg)),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    atomic_write_text(Path(out) / "results.json", json.dumps(to_plain(doc), indent=2))
    atomic_write_text(Path(out) / "tables.md", tables_markdown(results))
    return doc
