"""``vstrong import ...``: turn RELLIS-3D sequences, ROS bags and image folders into driving
logs."""

from __future__ import annotations

import importlib
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from vstrong.logs import VehicleGeometry, validate
from vstrong.logs.importing import check_import_config


def _run(importer: Callable[[], Path]) -> int:
    """Run an importer, printing its warnings (dropped frames) as one line each, then the
    imported log's summary."""
    from vstrong.utils.optional import MissingDependencyError

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            out = importer()
        except MissingDependencyError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        finally:
            for w in caught:
                print(f"warning: {w.message}", file=sys.stderr)
    report = validate(out)
    if report.error is not None:  # cannot happen for a log the writer published
        print(f"FAIL {out}\n  {report.error}")
        return 1
    print(f"OK   {out}")
    for key, value in report.summary.items():
        print(f"  {key + ' ':<15}{value}")  # a space after a long key
    return 0


# command -> (module, config dataclass, import function). Every flag of an import command
# but OUT and --quiet is the config field of the same name (or of the name in _RENAMED).
_IMPORTERS = {
    "rellis3d": ("vstrong.logs.rellis3d", "Rellis3DConfig", "import_rellis3d"),
    "rosbag": ("vstrong.logs.rosbag", "RosbagImportConfig", "import_rosbag"),
    "folder": ("vstrong.logs.folder", "FolderImportConfig", "import_folder"),
}
_RENAMED = {"rellis3d": {"ontology": "ontology_yaml"}}


def _import(command: str, flags: dict[str, Any]) -> int:
    """Build the importer's config from the command's flags and import into ``out``
    (progress unless ``quiet``); the module is imported only now so that ``--help`` of
    another command does not load it."""
    module_name, config_name, function_name = _IMPORTERS[command]
    module = importlib.import_module(module_name)
    fields = dict(flags)
    out, quiet = fields.pop("out"), fields.pop("quiet")
    renamed = _RENAMED.get(command, {})
    config = getattr(module, config_name)(**{renamed.get(k, k): v for k, v in fields.items()})
    # Every importer's numbers (rellis3d's too) are checked before its input is read.
    check_import_config(config)
    importer = getattr(module, function_name)
    return _run(lambda: importer(config, out, progress=not quiet))


def rellis3d(
    root: Path,
    out: Path,
    sequence: str = "00000",
    split: str | None = None,
    ontology: Path | None = None,
    max_frames: int | None = None,
    image_mode: Literal["copy", "link", "png"] = "copy",
    resize: tuple[int, int] | None = None,
    fill_radius_px: float = 13.0,
    lidar_height: float | None = None,
    sync_tolerance: float = 0.05,
    overwrite: bool = False,
    quiet: bool = False,
) -> int:
    """Import a RELLIS-3D sequence (images, label ids, LiDAR scans, SLAM poses,
    calibration) as a vstrong driving log.

    Occlusion depth comes from projecting each image's LiDAR scan into the camera; see
    docs/reproduce-rellis3d.md for the conventions and the paper's evaluation.

    Args:
        root: RELLIS-3D root holding the sequence folders (00000 ... 00004).
        out: output log folder.
        sequence: sequence folder name.
        split: only frames of a split list: train, val, test (ROOT/NAME.lst) or a list file.
        ontology: YAML overriding the traversable / non-traversable / ignored / lethal table.
        max_frames: import at most this many frames.
        image_mode: copy the source JPEGs, hard-link them, or re-encode as PNG.
        resize: WIDTH HEIGHT to resize images, labels and intrinsics to.
        fill_radius_px: fill depth this many source pixels around each LiDAR return (0: sparse).
        lidar_height: LiDAR height above the ground in metres (default: estimated from scans).
        sync_tolerance: largest image-to-scan time difference in seconds.
        overwrite: replace an existing log at OUT.
        quiet: no progress bar.
    """
    return _import("rellis3d", locals())


def rosbag(
    bag: Annotated[Path, tyro.conf.Positional],
    pose_source: str,
    out: Path,
    image_topic: str | None = None,
    camera_info_topic: str | None = None,
    cameras: tuple[str, ...] = (),
    depth_topic: str | None = None,
    camera_frame: str | None = None,
    camera_frame_convention: Literal["optical", "body"] = "optical",
    vehicle_frame: str | None = None,
    sync_tolerance: float = 0.05,
    max_pose_gap: float = 0.5,
    max_frames: int | None = None,
    image_format: Literal["png", "jpg"] = "png",
    overwrite: bool = False,
    quiet: bool = False,
) -> int:
    """Import a ROS 1 bag or a ROS 2 bag (sqlite3 or mcap) as a vstrong driving log.

    Reads raw or compressed images, camera_info intrinsics and distortion, poses from
    odometry or tf, T_vehicle_camera from /tf_static, and optional registered depth; images
    are synchronised to poses and depth, and dropped images are counted. Needs the
    optional 'rosbags' package (pip install 'vstrong[ros]').

    Args:
        bag: ROS 1 .bag file or ROS 2 bag folder.
        pose_source: odom:TOPIC (nav_msgs/Odometry) or tf:PARENT:CHILD.
        out: output log folder.
        image_topic: sensor_msgs/Image or CompressedImage topic (one camera).
        camera_info_topic: sensor_msgs/CameraInfo topic of the camera.
        cameras: several cameras into one rig log, each NAME=IMAGE_TOPIC,INFO_TOPIC[,DEPTH]
            (instead of --image-topic / --camera-info-topic / --depth-topic); each camera
            keeps its own rate.
        depth_topic: optional depth image topic (16UC1 mm, 32FC1 m), registered to the image.
        camera_frame: tf frame of the camera (default: camera_info's header.frame_id).
        camera_frame_convention: optical (z forward, ROS optical frame) or body (x forward).
        vehicle_frame: tf frame used as vehicle frame (default: the pose's child frame).
        sync_tolerance: largest image-to-depth time difference in seconds.
        max_pose_gap: drop images between pose samples farther apart than this (s).
        max_frames: import at most this many frames.
        image_format: how the log stores images.
        overwrite: replace an existing log at OUT.
        quiet: no progress bar.
    """
    return _import("rosbag", locals())


def folder(
    images: Path,
    camera_info: Path,
    extrinsics: Path,
    out: Path,
    poses: Path | None = None,
    extrinsics_key: str | None = None,
    poses_frame: str | None = None,
    pose_format: Literal["auto", "csv", "tum", "kitti"] = "auto",
    pose_stamps: Path | None = None,
    pose_rate_hz: float | None = None,
    pose_start: float | None = None,
    frames_csv: Path | None = None,
    image_glob: str | None = None,
    undistort: bool = False,
    hold_first_pose: float | None = None,
    no_trajectory: tyro.conf.FlagCreatePairsOff[bool] = False,
    clouds: Path | None = None,
    lidar_key: str | None = None,
    vehicle_key: str | None = None,
    base_height: float | None = None,
    camera_height: float | None = None,
    vehicle: VehicleGeometry = VehicleGeometry(),  # noqa: B008 - frozen, tyro reads it
    resize: tuple[int, int] | None = None,
    fill_radius_px: float = 13.0,
    ground_range: tuple[float, float] | None = None,
    sync_tolerance: float = 0.05,
    max_pose_gap: float = 0.5,
    resample_hz: float | None = None,
    max_frames: int | None = None,
    image_format: Literal["png", "jpg"] = "png",
    ego_mask: Path | None = None,
    cameras: tuple[str, ...] | None = None,
    name: str | None = None,
    overwrite: bool = False,
    quiet: bool = False,
) -> int:
    """Import images, camera_info, extrinsics, poses and clouds as a log (docs/import-folder.md).

    Stamps from --frames-csv or the names; poses of --poses-frame (CSV, TUM, KITTI); the vehicle
    frame from --base-height, --camera-height, --vehicle-key or a ground fit; --cameras: a rig log.

    Args:
        images: folder of the camera images (.png, .jpg).
        camera_info: ROS camera_info YAML of the camera.
        extrinsics: YAML with T_base_camera (a plain 4x4, or under --extrinsics-key).
        out: output log folder.
        poses: pose file (csv, tum or kitti); optional only with --no-trajectory.
        extrinsics_key: key of T_base_camera in the extrinsics YAML.
        poses_frame: extrinsics key of the frame the poses are of (T_base_sensor).
        pose_format: auto (by extension / column count), csv, tum or kitti.
        pose_stamps: KITTI: file with one stamp per pose row.
        pose_rate_hz: KITTI without stamps: the pose rate.
        pose_start: KITTI with a rate: time of the first pose (default: first image).
        frames_csv: stamp,filename table of the images (default: stamps from the names).
        image_glob: only images whose file name matches this glob (one camera of several).
        undistort: remap the images to a pinhole camera (for distortions the log cannot hold).
        hold_first_pose: images up to this many s before the first pose get it (warned).
        no_trajectory: stand-in poses, no future path (evaluation against geometry only).
        clouds: folder of LiDAR clouds (.npz .npy .bin .pcd) named by their stamps.
        lidar_key: extrinsics key of the LiDAR (T_base_lidar; default --poses-frame).
        vehicle_key: extrinsics key of a frame on the ground (e.g. base_footprint).
        base_height: height of the base frame above the ground, metres.
        camera_height: height of the camera above the ground, metres.
        vehicle: vehicle geometry for log.yaml (track width for the footprints).
        resize: WIDTH HEIGHT to resize images and intrinsics to.
        fill_radius_px: fill depth this many source pixels around each return (0: sparse).
        ground_range: MIN MAX horizontal distance (m) of the ground fit around the base.
        sync_tolerance: largest image-to-pose / image-to-cloud time difference (s).
        max_pose_gap: keep images between pose samples at most this far apart (s).
        resample_hz: resample the poses at this rate (for sparse key-frame poses).
        max_frames: import at most this many frames.
        image_format: how the log stores images.
        ego_mask: PNG non-zero on the robot ({name}: per camera) or a polygon YAML.
        cameras: several cameras into one rig log: names (front,left,...) or all (monoforce layout).
        name: log name (default: the image folder's name).
        overwrite: replace an existing log at OUT.
        quiet: no progress bar.
    """
    return _import("folder", locals())
