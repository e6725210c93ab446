"""mmdslam_ros: RGB-D point-line SLAM with a Multi-Meta Gaussian Splatting map.

Core packages (`tracking`, `mapping`, `datasets`, `evaluation`) never import rclpy;
ROS glue lives in `nodes` (every message conversion in `nodes.messages`) and `pipeline`.
"""

__version__ = '0.1.0'
