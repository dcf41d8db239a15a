"""Only vstrong.ros1 imports rospy and the ROS 1 message packages, and only lazily:
importing vstrong.ros1 (or the CLI) loads none of them."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "src" / "vstrong"
ROS1_MODULES = {"rospy", "rosgraph", "genpy", "nav_msgs", "sensor_msgs", "tf2_msgs", "std_msgs"}


def test_only_ros1_imports_rospy():
    bad = []
    for path in PACKAGE.rglob("*.py"):
        if path.is_relative_to(PACKAGE / "ros1"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom) and not node.level
                else []
            )
            bad += [f"{path}:{node.lineno}: {n}" for n in names if n.split(".")[0] in ROS1_MODULES]
    assert not bad, "\n".join(bad)


def test_importing_the_node_package_loads_no_ros():
    code = (
        "import sys, vstrong.ros1, vstrong.ros1.command, vstrong.cli.ros1; "
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {sorted(ROS1_MODULES)}); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
