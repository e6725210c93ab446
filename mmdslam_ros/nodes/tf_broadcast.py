"""TF broadcasting through tf2_ros where a ROS install provides it (DESIGN §4).

tf2_ros has no PyPI wheel, so a pip-only install cannot publish /tf: `TfBroadcaster`
then says once, at start-up, that TF is off and drops every transform (~/pose and
~/odom still carry the pose). The transforms themselves come from `tf_tree` and
`messages.transform_stamped`.
"""
from __future__ import annotations

import numpy as np


def tf2_available() -> bool:
    """Return whether tf2_ros can be imported (a full ROS 2 install)."""
    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        return False
    return True


class TfBroadcaster:
    """Dynamic and static transform broadcasters of a node, or nothing without tf2_ros.

    Args:
        node: the rclpy node that owns the publishers.
        enabled: the node's publish_tf parameter.
    """

    def __init__(self, node, enabled: bool = True):
        self.enabled = False
        self.reason = ''
        self._node = node
        self._dynamic = self._static = None
        self._buffer = self._listener = None
        if not enabled:
            self.reason = 'publish_tf is false'
        else:
            try:
                import tf2_ros
            except ImportError as exc:
                self.reason = (f'tf2_ros cannot be imported ({exc}); it comes with a ROS 2 '
                               'install, not from PyPI')
            else:
                self._dynamic = tf2_ros.TransformBroadcaster(node)
                self._static = tf2_ros.StaticTransformBroadcaster(node)
                self.enabled = True
        if self.enabled:
            node.get_logger().info('TF on: broadcasting map -> odom -> base and the static '
                                   'camera and world frames')
        else:
            node.get_logger().info(f'TF is off: {self.reason}; ~/pose and ~/odom still '
                                   'carry the pose')

    def send(self, transforms: list) -> None:
        """Broadcast TransformStamped messages on /tf (nothing when TF is off)."""
        if self.enabled and transforms:
            self._dynamic.sendTransform(transforms)

    def send_static(self, transforms: list) -> None:
        """Latch TransformStamped messages on /tf_static (nothing when TF is off)."""
        if self.enabled and transforms:
            self._static.sendTransform(transforms)

    def lookup(self, parent: str, child: str) -> np.ndarray | None:
        """Return child's pose [4, 4] in parent from TF (e.g. a robot description), or None.

        The first call starts a listener; until the transform has arrived it returns None.
        """
        if not self.enabled:
            return None
        import tf2_ros
        from rclpy.time import Time

        from mmdslam_ros.nodes.messages import transform_to_matrix
        if self._buffer is None:
            self._buffer = tf2_ros.Buffer()
            self._listener = tf2_ros.TransformListener(self._buffer, self._node)
        try:
            msg = self._buffer.lookup_transform(parent, child, Time())
        except (tf2_ros.LookupException, tf2_ros.ConnectivityException,
                tf2_ros.ExtrapolationException):
            return None
        return transform_to_matrix(msg)
