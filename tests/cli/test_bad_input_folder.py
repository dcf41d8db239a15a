"""``vstrong import folder`` run as a user runs it: bad inputs give one line on stderr naming
the file (exit 1, no traceback, no log written); the real TRADR sample imports (skipped when
../shared/data is absent)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support.folder import IMAGE_TIMES, TRADR, make_folder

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


def torn_cloud(paths: dict[str, Path]) -> str:
    """The .bin cloud cut 14 bytes short: 16 k + 2 bytes, which np.fromfile reads as whole
    points (the torn float dropped silently) and the old float-count check let through."""
    path = paths["clouds"] / "1000_000000000.bin"
    data = path.read_bytes()
    path.write_bytes(data[:-14])
    return path.name


def empty_image(paths: dict[str, Path]) -> str:
    path = sorted(paths["images"].iterdir())[1]
    path.write_bytes(b"")
    return path.name


@dataclass
class Case:
    id: str
    flags: dict[str, str]
    names: tuple[str, ...]
    """Strings the one stderr line must contain; "FILE" is what ``edit`` returns."""
    edit: Callable[[dict[str, Path]], str] | None = None


CASES = [
    # Impossible numbers: refused before any input is read (a traceback from the camera
    # model or the log writer before).
    Case("resize 0 0", {"resize": "0 0"}, ("--resize 0 0", "positive integers")),
    Case("resize -5 10", {"resize": "-5 10"}, ("--resize -5 10", "positive integers")),
    Case("base-height nan", {"base_height": "nan"}, ("--base-height", "finite", "nan")),
    # A nested config's own check, through tyro: one line naming the flag, not a box.
    Case("vehicle.track-width -1", {"vehicle.track_width": "-1"},
         ("--vehicle.track-width", "must be positive")),
    # Broken inputs.
    Case("torn .bin cloud", {}, ("FILE", "not a multiple of 16", "torn"), torn_cloud),
    Case("zero-byte image", {}, ("FILE", "empty file (0 bytes)"), empty_image),
]  # fmt: skip


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
@pytest.mark.slow
def test_bad_folder_input_is_one_line(case: Case, tmp_path: Path) -> None:
    paths = make_folder(tmp_path / "src")
    file = case.edit(paths) if case.edit is not None else ""
    args = folder_args(paths, tmp_path / "log")
    for key, value in case.flags.items():
        args += [f"--{key.replace('_', '-')}", *value.split()]
    names = [file if n == "FILE" else n for n in case.names]
    assert_one_line_error(run_vstrong(args), "import folder", *names)
    assert not (tmp_path / "log").exists()


@pytest.mark.slow
def test_poses_ending_before_the_images_drop_the_uncovered_images(tmp_path: Path) -> None:
    """Poses that stop 20 ms before the last image (within --sync-tolerance of it): that
    image is dropped and counted, as documented, not kept into a log the writer refuses
    (the import used to abort naming the writer's temporary folder)."""
    paths = make_folder(tmp_path / "src")
    lines = paths["poses"].read_text().splitlines()
    keep = [lines[0]] + [x for x in lines[1:] if float(x.split()[0]) <= IMAGE_TIMES[1]]
    last = lines[len(keep)].split()
    last[0] = f"{IMAGE_TIMES[2] - 0.02:.3f}"
    paths["poses"].write_text("\n".join([*keep, " ".join(last)]) + "\n")
    out = tmp_path / "log"
    res = run_vstrong(folder_args(paths, out))
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr and ".tmp" not in res.stderr
    assert "dropped 1 of 3 images (1 outside the pose times)" in res.stderr, res.stderr
    from vstrong.logs import Log

    log = Log.open(out)
    assert len(log) == 2
    assert log.meta.source["dropped"]["outside the pose times"] == 1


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
