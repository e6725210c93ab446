"""mmdslam_ros: RGB-D point-line SLAM with a Multi-Meta Gaussian Splatting map.

Core packages (`tracking`, `mapping`, `datasets`, `evaluation`) never import rclpy;
ROS glue lives in `nodes` and `ros_conversions`.
"""

__version__ = '0.1.0'
