"""Shared fixtures of the label tests: small analytic logs, built once per session."""

from __future__ import annotations

import numpy as np
import pytest
from labels_scenes import Scene, path_poses, straight_poses, write_log

from vstrong.logs import Log


@pytest.fixture(scope="session")
def flat_log(tmp_path_factory) -> Log:
    """Straight drive at 2 m/s, poses at 10 Hz (0.2 m apart), 3 frames at 1 s spacing."""
    scene = Scene(ego_rows=6)
    t, T = straight_poses(420)
    return Log.open(
        write_log(tmp_path_factory.mktemp("flat") / "log", scene, t, T, [0.0, 1.0, 2.0])
    )


@pytest.fixture(scope="session")
def box_log(tmp_path_factory) -> Log:
    """Flat drive with a tall box across the path, its front face at x = 10.1 m."""
    scene = Scene(boxes=[(10.1, 11.1, -2.0, 2.0, 3.0)])
    t, T = straight_poses(420)
    return Log.open(write_log(tmp_path_factory.mktemp("box") / "log", scene, t, T, [0.0]))


@pytest.fixture(scope="session")
def detour_log(tmp_path_factory) -> Log:
    """The path swerves 20 m to the left (out of view) between x = 12 and 30 m and
    comes back to y = 0 for x > 40 m."""
    x = np.arange(0.0, 90.0, 0.2)
    y = 20.0 * (np.clip((x - 12) / 6, 0, 1) - np.clip((x - 30) / 6, 0, 1))
    y = np.convolve(np.pad(y, 10, mode="edge"), np.ones(21) / 21, mode="valid")
    t, T = path_poses(np.stack([x, y], axis=1))
    scene = Scene(pitch=0.05, width=160, height=120, fx=120.0, fy=120.0)
    return Log.open(write_log(tmp_path_factory.mktemp("detour") / "log", scene, t, T, [0.0]))
