"""A minimal tf tree: the latest transform of every parent -> child edge, and lookups.

The node needs two things from tf: the camera extrinsics once (``/tf_static``, possibly
through intermediate links) and, with ``pose_source: tf``, ``T_odom_base`` each time an
edge on the odom -> base chain moves. Interpolation in time happens in the runtime's pose
buffer, so the latest transform per edge is all this keeps (no tf2 dependency).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vstrong.geometry import se3_compose, se3_inverse
from vstrong.ros1.convert import frame_name, stamp_to_sec, transform_matrix


@dataclass
class Edge:
    """One tf edge: ``T_parent_child`` (4, 4) at ``stamp`` seconds."""

    parent: str
    T_parent_child: NDArray[np.float64]
    stamp: float
    static: bool


class TfTree:
    """Latest transforms by child frame (tf is a tree: one parent per child)."""

    def __init__(self) -> None:
        self.edges: dict[str, Edge] = {}

    def add_message(self, msg: Any, static: bool = False) -> list[tuple[str, float]]:
        """Add a tf2_msgs/TFMessage; returns the ``(child, stamp)`` of the edges it set."""
        changed = []
        for tr in msg.transforms:
            child = frame_name(tr.child_frame_id)
            parent = frame_name(tr.header.frame_id)
            if not child or not parent or child == parent:
                continue
            T = transform_matrix(tr.transform.translation, tr.transform.rotation)
            stamp = stamp_to_sec(tr.header.stamp)
            self.edges[child] = Edge(parent, T, stamp, static)
            changed.append((child, stamp))
        return changed

    def _to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.edges and len(chain) <= len(self.edges) + 1:
            chain.append(self.edges[chain[-1]].parent)
        return chain

    def path(self, target: str, source: str) -> list[str] | None:
        """Child frames of the edges between ``target`` and ``source`` (None: not connected)."""
        up_t, up_s = self._to_root(target), self._to_root(source)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            return None
        return up_s[: up_s.index(common)] + up_t[: up_t.index(common)]

    def _T_ancestor(self, chain: list[str], ancestor: str) -> NDArray[np.float64]:
        mats = []
        for f in chain:
            if f == ancestor:
                break
            mats.append(self.edges[f].T_parent_child)
        return se3_compose(*reversed(mats)) if mats else np.eye(4)

    def lookup(self, target: str, source: str) -> NDArray[np.float64] | None:
        """``T_target_source`` (4, 4) from the latest edges, or None when not connected."""
        target, source = frame_name(target), frame_name(source)
        up_t, up_s = self._to_root(target), self._to_root(source)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            return None
        T_common_source = self._T_ancestor(up_s, common)
        T_common_target = self._T_ancestor(up_t, common)
        return se3_compose(se3_inverse(T_common_target), T_common_source)
