"""``vstrong ros1``: the live ROS 1 node (flags and help in :mod:`vstrong.ros1.command`)."""

from __future__ import annotations

from vstrong.ros1.command import ros1

__all__ = ["ros1"]
