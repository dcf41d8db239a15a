"""``python -m vstrong.ros1 [flags] [ROS remappings]``: the node, as roslaunch starts it.

ROS remapping arguments (``name:=value``, and the ``__name:=`` / ``__log:=`` that
roslaunch adds) are left to rospy, which reads them from ``sys.argv``; the rest are the
flags of ``vstrong ros1``. Errors of the user's input print as one line, as in the CLI.
"""

from __future__ import annotations

import os
import sys

# Passive OpenMP waiting, as in the CLI: set before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main() -> int:
    import tyro

    from vstrong.ros1.command import ros1
    from vstrong.utils.errors import UserError

    args = [a for a in sys.argv[1:] if ":=" not in a]
    try:
        return int(tyro.cli(ros1, args=args, prog="python -m vstrong.ros1"))
    except (UserError, FileNotFoundError) as e:
        print(f"vstrong ros1: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
