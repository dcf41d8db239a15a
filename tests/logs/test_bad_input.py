"""Every bad-input case of the log format raises its own error naming file and line."""

import shutil

import cv2
import numpy as np
import pytest

from vstrong.logs import (
    BevMapError,
    FormatVersionError,
    ImageSizeError,
    Log,
    LogError,
    LogFormatError,
    MissingFileError,
    PathOutsideLogError,
    PoseError,
    TableError,
    TimestampError,
    validate,
)


def edit_line(path, line, func):
    lines = path.read_text().splitlines()
    lines[line - 1] = func(lines[line - 1])
    path.write_text("\n".join(lines) + "\n")


def set_cell(path, line, column, value):
    def f(text):
        cells = text.split(",")
        cells[column] = value
        return ",".join(cells)

    edit_line(path, line, f)


def test_missing_folder_and_yaml(tmp_path):
    with pytest.raises(MissingFileError, match="does not exist"):
        Log.open(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingFileError, match=r"log\.yaml is missing"):
        Log.open(tmp_path / "empty")


def test_missing_image_file(small_log):
    (small_log / "images" / "000002.png").unlink()
    with pytest.raises(MissingFileError) as e:
        Log.open(small_log)
    assert e.value.path.name == "frames.csv" and e.value.line == 4
    assert "images/000002.png" in str(e.value) and "line 4" in str(e.value)


def test_missing_ego_mask_and_bev_map(small_log):
    (small_log / "ego_mask.png").unlink()
    with pytest.raises(MissingFileError, match="ego_mask"):
        Log.open(small_log)


def test_missing_bev_map(small_log):
    (small_log / "bev_map.npz").unlink()
    with pytest.raises(MissingFileError, match="bev_map"):
        Log.open(small_log)


def test_corrupt_bev_map(small_log):
    (small_log / "bev_map.npz").write_bytes(b"not a zip")
    log = Log.open(small_log)
    with pytest.raises(BevMapError, match=r"bev_map\.npz"):
        _ = log.bev_map


@pytest.mark.parametrize("bad", ["../outside.png", "/etc/passwd", "images/../../x.png"])
def test_path_outside_log(small_log, bad):
    set_cell(small_log / "frames.csv", 3, 2, bad)
    with pytest.raises(PathOutsideLogError) as e:
        Log.open(small_log)
    assert e.value.line == 3 and "frames.csv" in str(e.value)


def test_image_size_disagrees_with_camera(small_log):
    cv2.imwrite(str(small_log / "images" / "000001.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ImageSizeError, match=r"10x10 but the camera is 32x24") as e:
        Log.open(small_log)
    assert e.value.line == 3


def test_depth_size_disagrees(small_log):
    cv2.imwrite(str(small_log / "depth" / "000003.png"), np.zeros((24, 31), np.uint16))
    with pytest.raises(ImageSizeError, match="depth"):
        Log.open(small_log)


@pytest.mark.parametrize(("value", "kind"), [("0.5", "duplicate"), ("0.1", "decreasing")])
def test_non_monotonic_frame_timestamps(small_log, value, kind):
    # Line 4 is the third frame (t = 1.0); line 3 has t = 0.5.
    set_cell(small_log / "frames.csv", 4, 1, value)
    with pytest.raises(TimestampError, match=kind) as e:
        Log.open(small_log)
    assert e.value.line == 4


def test_frame_outside_pose_range(small_log):
    set_cell(small_log / "frames.csv", 5, 1, "99")
    with pytest.raises(TimestampError, match="outside the pose table"):
        Log.open(small_log)


def test_non_monotonic_pose_timestamps(small_log):
    set_cell(small_log / "poses.csv", 5, 0, "0.1")  # line 4 has t = 0.2
    with pytest.raises(TimestampError, match="decreasing pose timestamp") as e:
        Log.open(small_log)
    assert e.value.line == 5 and e.value.path.name == "poses.csv"


def test_nan_pose(small_log):
    set_cell(small_log / "poses.csv", 7, 4, "nan")
    with pytest.raises(PoseError, match="NaN") as e:
        Log.open(small_log)
    assert e.value.line == 7


def test_non_orthonormal_pose(small_log):
    set_cell(small_log / "poses.csv", 6, 1, "1.2")
    with pytest.raises(PoseError, match="not orthonormal") as e:
        Log.open(small_log)
    assert e.value.line == 6


def test_unparseable_pose_row(small_log):
    set_cell(small_log / "poses.csv", 3, 2, "abc")
    with pytest.raises(TableError, match="not a number") as e:
        Log.open(small_log)
    assert e.value.line == 3


def test_bad_frame_table_rows(small_log):
    edit_line(small_log / "frames.csv", 1, lambda s: "idx,t,image,depth,label")
    with pytest.raises(TableError, match="header") as e:
        Log.open(small_log)
    assert e.value.line == 1


def test_unknown_format_version(small_log):
    y = small_log / "log.yaml"
    y.write_text(y.read_text().replace("format_version: 1", "format_version: 7"))
    with pytest.raises(FormatVersionError, match="unknown format_version 7"):
        Log.open(small_log)


def test_bad_yaml_fields(small_log):
    y = small_log / "log.yaml"
    original = y.read_text()
    y.write_text(original.replace("fx: 20.0", "fx: fast"))
    with pytest.raises(LogFormatError, match=r"camera\.fx: expected a finite number, got 'fast'"):
        Log.open(small_log)
    y.write_text(original + "\n: [unclosed\n")
    with pytest.raises(LogFormatError, match="not valid YAML"):
        Log.open(small_log)
    y.write_text("- a list\n")
    with pytest.raises(LogFormatError, match="mapping"):
        Log.open(small_log)
    y.write_text("format_version: 1\n")
    with pytest.raises(LogFormatError, match="camera: missing key"):
        Log.open(small_log)


def test_yaml_is_loaded_safely(small_log):
    y = small_log / "log.yaml"
    y.write_text("!!python/object/apply:os.system ['echo pwned']\n" + y.read_text())
    with pytest.raises(LogFormatError, match="not valid YAML"):
        Log.open(small_log)


def test_non_rigid_camera_extrinsic(small_log):
    y = small_log / "log.yaml"
    text = y.read_text()
    y.write_text(text.replace("- [0.0, 0.0, 1.0, 0.0]", "- [0.0, 0.0, 2.0, 0.0]", 1))
    with pytest.raises(LogFormatError, match="T_vehicle_camera: not a rigid transform"):
        Log.open(small_log)


# (what log.yaml says, what it is edited to, what the one-line error must contain).
# Each of these was accepted before log.yaml went through the strict builder: a quoted
# 'false' made the class lethal, negative sizes reached the planner, a misspelt key fell
# back to the default, and a bad colour raised a bare int() ValueError.
STRICT_YAML = [
    (
        "name: tall grass, traversability: non_traversable, lethal: false",
        "name: tall grass, traversability: non_traversable, lethal: 'false'",
        "ontology[3].lethal: expected true or false, got 'false' (class 'tall grass')",
    ),
    ("lethal: true}", "lethal: 1}", "ontology[2].lethal: expected true or false, got 1"),
    ("wheelbase: 2.5", "wheelbase: -2.5", "vehicle.wheelbase: must be positive, got -2.5"),
    ("length: 3.5", "length: -3.5", "vehicle.length: must be positive, got -3.5"),
    ("track_width: 1.6", "track_width: 0", "vehicle.track_width: must be positive, got 0"),
    ("width: 1.9", "width: '1.9'", "vehicle.width: expected a finite number, got '1.9'"),
    ("rear_overhang: 0.5", "rear_overhang: 9.0", "vehicle.rear_overhang: must be between 0"),
    (
        "track_width: 1.6",
        "track_widht: 0.4",
        "vehicle.track_widht: unknown key (did you mean "
        "track_width? known: track_width, wheelbase, length, width, rear_overhang)",
    ),
    (
        "color: [140, 110, 80]",
        "color: [red, 1]",
        "ontology[1].color: expected a list of 3 integers or null, got ['red', 1] (class 'dirt')",
    ),
    (
        "color: [140, 110, 80]",
        "color: [140, 110, 300]",
        "ontology[1].color: expected three integers in 0..255, got [140, 110, 300] (class 'dirt')",
    ),
    ("color: [140, 110, 80]", "colour: [140, 110, 80]", "ontology[1].colour: unknown key"),
    ("width: 32", "width: '32'", "camera.width: expected an integer, got '32'"),
    ("width: 32", "width: 32.0", "camera.width: expected an integer, got 32.0"),
    ("fy: 20.0", "fy: -20.0", "camera: focal lengths must be positive"),
    ("distortion: []", "distortion: [0.1]", "camera: distortion needs 4 or 5 coefficients"),
    ("distortion: []", "distortion: [a, b, c, d]", "camera.distortion[0]: expected a finite"),
    ("scale: 0.001", "scale: 0", "depth.scale: must be positive, got 0"),
    ("encoding: png16", "encoding: png", "depth.encoding: expected one of 'png16', 'npy'"),
    ("- [0.0, 0.0, 1.0, 0.0]", "- [0.0, 0.0, one, 0.0]", "T_vehicle_camera[0][2]: expected a "),
    ("- [0.0, 0.0, 1.0, 0.0]\n", "", "T_vehicle_camera: expected a 4x4 matrix"),
    ("name: tiny", "nmae: tiny", "nmae: unknown key (did you mean name?"),
    ("name: tiny", "name: 7", "name: expected a string, got 7"),
    ("frames: frames.csv", "frames: [frames.csv]", "frames: expected a string"),
    ("ego_mask: ego_mask.png", "ego_mask: 3", "ego_mask: expected a string or null, got 3"),
    ("format_version: 1", "format_version: 1.0", "format_version: expected an integer, got 1.0"),
    ("{id: 0, name: sky,", "{id: '0', name: sky,", "ontology[0].id: expected an integer"),
    ("{id: 0, name: sky,", "{name: sky,", "ontology[0].id: missing key (class 'sky')"),
    (
        "traversability: ignored",
        "traversability: unknown",
        "ontology[0].traversability: expected one of 'traversable', 'non_traversable', 'ignored'",
    ),
    (
        "{id: 2, name: tree, traversability: non_traversable, lethal: true}",
        "{id: 2, name: tree, traversability: traversable, lethal: true}",
        "ontology: class 2 (tree) is lethal but not non_traversable",
    ),
]


@pytest.mark.parametrize(
    ("old", "new", "message"),
    STRICT_YAML,
    ids=[row[1].strip() or "short matrix" for row in STRICT_YAML],
)
def test_log_yaml_is_parsed_strictly(small_log, old, new, message):
    y = small_log / "log.yaml"
    text = y.read_text()
    assert old in text, old
    y.write_text(text.replace(old, new, 1))
    with pytest.raises(LogFormatError) as e:
        Log.open(small_log)
    line = str(e.value)
    assert line.startswith(str(y) + ": ") and message in line, line
    assert "\n" not in line


def test_vehicle_and_ontology_checks_hold_for_code_too():
    from vstrong.logs import DepthSpec, OntologyClass, VehicleGeometry
    from vstrong.utils.errors import ConfigError

    with pytest.raises(ConfigError, match="wheelbase: must be positive"):
        VehicleGeometry(wheelbase=-2.5)
    with pytest.raises(ConfigError, match="scale: must be positive"):
        DepthSpec(scale=0.0)
    with pytest.raises(ConfigError, match="color: expected three integers"):
        OntologyClass(1, "dirt", "traversable", color=(1, 2, 256))


def test_validate_reports_instead_of_raising(small_log, tmp_path):
    good = validate(small_log)
    assert good.ok and good.summary["frames"] == 4
    bad = tmp_path / "bad"
    shutil.copytree(small_log, bad)
    (bad / "depth" / "000000.png").unlink()
    report = validate(bad)
    assert not report.ok and isinstance(report.error, MissingFileError)


def test_deep_check_finds_corrupt_file(small_log):
    (small_log / "labels" / "000001.png").write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + b"\0" * 4
        + b"IHDR"
        + (32).to_bytes(4, "big")
        + (24).to_bytes(4, "big")
    )
    assert validate(small_log).ok  # header looks fine
    report = validate(small_log, deep=True)
    assert not report.ok and report.error.line == 3


def test_unreadable_image_names_the_row(small_log):
    (small_log / "images" / "000003.png").write_bytes(b"garbage")
    with pytest.raises(LogError) as e:
        Log.open(small_log)
    assert e.value.path.name == "frames.csv" and e.value.line == 5
    assert "not a readable image" in str(e.value)
