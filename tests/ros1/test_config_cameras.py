"""The node's ``cameras`` parameter: defaults beside each image topic, and one-line errors
naming the camera's key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vstrong.ros1.config import build_config
from vstrong.utils.config import ConfigFieldError


def cams(*entries: dict) -> dict:
    return {"cameras": list(entries)}


def test_each_camera_gets_its_topics_and_extrinsics() -> None:
    T = np.eye(4)
    T[0, 3] = 0.4
    cfg = build_config(
        [
            (
                "p",
                cams(
                    {"name": "front", "image_topic": "/f/image_raw", "T_base_camera": T.tolist()},
                    {"name": "rear", "image_topic": "/r/image_raw/compressed"},
                ),
            )
        ]
    )
    front, rear = cfg.cameras
    assert front.resolved_camera_info_topic == "/f/camera_info" and not front.compressed
    assert rear.resolved_camera_info_topic == "/r/camera_info" and rear.compressed
    assert rear.resolved_cost_image_topic == "/vstrong/rear/cost_image"
    np.testing.assert_array_equal(front.extrinsics(), T)
    assert rear.extrinsics() is None and rear.load_ego_mask() is None


@pytest.mark.parametrize(
    ("layer", "match"),
    [
        (cams({"name": "Front", "image_topic": "/f"}), r"cameras\[0\]\.name.*lower-case"),
        (cams({"name": "front"}), r"cameras\[0\]\.image_topic"),
        (
            cams({"name": "a", "image_topic": "/x"}, {"name": "a", "image_topic": "/y"}),
            "names must differ",
        ),
        (
            cams({"name": "a", "image_topic": "/x"}, {"name": "b", "image_topic": "/x"}),
            "image topics must differ",
        ),
        (
            cams(
                {
                    "name": "a",
                    "image_topic": "/x",
                    "T_base_camera": np.diag([1.0, 1, -1, 1]).tolist(),
                }
            ),
            r"cameras\[0\]\.T_base_camera.*determinant -1",
        ),
        (cams({"name": "a", "image_topic": "/x", "ego_mask": "/nonexistent.png"}), "ego_mask"),
        (
            cams({"name": "a", "image_topic": "/x", "ego_mask": "BROKEN"}),
            r"cameras\[0\]\.ego_mask: .*broken\.png",
        ),
    ],
)
def test_bad_cameras_are_refused_naming_the_key(layer: dict, match: str, tmp_path: Path) -> None:
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    if "cameras" in layer:
        entries = [
            {**c, "ego_mask": str(broken)} if c.get("ego_mask") == "BROKEN" else c
            for c in layer["cameras"]
        ]
        layer = {**layer, "cameras": entries}
    with pytest.raises(ConfigFieldError, match=match):
        build_config([("params.yaml", {"model": str(tmp_path), **layer})])
