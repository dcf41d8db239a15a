"""The live ROS 1 node (``vstrong ros1`` / ``python -m vstrong.ros1``).

The only package that imports rospy, and only when the node runs (:func:`require_rospy`),
so the rest of vstrong works without ROS. The conversions (:mod:`vstrong.ros1.convert`)
and the tf tree (:mod:`vstrong.ros1.tf`) need no rospy. See ``docs/deploy.md``.
"""

from vstrong.ros1.config import Ros1Config, build_config, read_params_file
from vstrong.ros1.node import Ros1Error, Ros1Node, require_rospy, run_node
from vstrong.ros1.tf import TfTree

__all__ = [
    "Ros1Config",
    "Ros1Error",
    "Ros1Node",
    "TfTree",
    "build_config",
    "read_params_file",
    "require_rospy",
    "run_node",
]
