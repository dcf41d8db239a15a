"""``vstrong import folder`` run as a user runs it: bad inputs give one line on stderr naming
the file (exit 1, no traceback, no log written); the real TRADR sample imports (skipped when
../shared/data is absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.folder import TRADR, make_folder

from .bad_input import assert_one_line_error, run_vstrong


def folder_args(paths: dict[str, Path], out: Path, **flags: str) -> list[str]:
    args = [
        "import",
        "folder",
        "--images",
        paths["images"],
        "--camera-info",
        paths["camera_info"],
        "--extrinsics",
        paths["extrinsics"],
        "--poses",
        paths["poses"],
        "--extrinsics-key",
        "T_base_link__camera",
        "--poses-frame",
        "T_base_link__lidar",
        "--clouds",
        paths["clouds"],
        "--out",
        out,
        "--quiet",
    ]
    for k, v in flags.items():
        args += [f"--{k.replace('_', '-')}", v]
    return [str(a) for a in args]


def test_missing_extrinsics_key(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    res = run_vstrong(
        folder_args(paths, tmp_path / "log", extrinsics_key="T_base_link__camera_front")
    )
    line = assert_one_line_error(
        res,
        "import folder",
        "extrinsics.yaml",
        "'T_base_link__camera_front'",
        "T_base_link__camera",
    )
    assert "keys:" in line
    assert not (tmp_path / "log").exists()


def test_pose_csv_with_11_columns(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    bad = tmp_path / "poses.csv"
    bad.write_text(
        "stamp,T00,T01,T02,T03,T10,T11,T12,T13,T20,T21,T22,T23\n"
        "1000.0,1,0,0,0,0,1,0,0,0,0,1,0\n"
        "1000.1,1,0,0,0,0,1,0,0,0,0\n"
    )
    res = run_vstrong(folder_args(paths, tmp_path / "log", poses=str(bad)))
    assert_one_line_error(res, "poses.csv, line 3", "13 columns", "got 11")
    assert not (tmp_path / "log").exists()


@pytest.mark.slow
def test_camera_info_without_k_and_unstamped_image(tmp_path) -> None:
    paths = make_folder(tmp_path / "src")
    no_k = tmp_path / "camera.yaml"
    no_k.write_text("image_width: 64\nimage_height: 48\ndistortion_model: plumb_bob\n")
    res = run_vstrong(folder_args(paths, tmp_path / "log", camera_info=str(no_k)))
    assert_one_line_error(res, "camera.yaml", "no camera_matrix (or K)")
    (paths["images"] / "left.png").write_bytes(b"")
    res = run_vstrong(folder_args(paths, tmp_path / "log"))
    assert_one_line_error(res, "images", "carry no timestamp", "left.png")


@pytest.mark.slow
def test_tradr_sample_imports(tmp_path) -> None:
    if not TRADR.is_dir():
        pytest.skip(f"the real TRADR sample is not available at {TRADR}")
    calib = TRADR / "calibration"
    out = tmp_path / "tradr"
    res = run_vstrong(
        [
            "import",
            "folder",
            "--images",
            TRADR / "images",
            "--camera-info",
            calib / "cameras" / "camera_front.yaml",
            "--extrinsics",
            calib / "transformations.yaml",
            "--extrinsics-key",
            "T_base_link__camera_front",
            "--poses",
            TRADR / "poses" / "lidar_poses.csv",
            "--poses-frame",
            "T_base_link__os_sensor",
            "--clouds",
            TRADR / "clouds",
            "--vehicle-key",
            "T_base_link__base_footprint",
            "--vehicle.track-width",
            "0.5",
            "--vehicle.length",
            "1.0",
            "--vehicle.width",
            "0.6",
            "--max-pose-gap",
            "5",
            "--resample-hz",
            "2",
            "--name",
            "tradr-sample",
            "--out",
            out,
            "--quiet",
        ]
    )
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    assert res.stdout.startswith(f"OK   {out}")
    assert "tradr-sample" in res.stdout and "1920x1200" in res.stdout
    check = run_vstrong(["logs", "check", out, "--deep"])
    assert check.returncode == 0 and "frames         1" in check.stdout, check.stdout
