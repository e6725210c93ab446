"""Replay a rosbag2 bag with /clock into the SLAM nodes on sim time.

    ros2 launch mmdslam_ros bag.launch.py bag:=/path/to/recording [rate:=1.0] [rviz:=true]
        [realsense_topics:=true]

`replay` (this package's player, no ros2bag needed) publishes the bag's messages with
their recorded stamps and the recorded time on /clock; slam.launch.py runs with
use_sim_time:=true, so timers and stamps follow the recording. A bag recorded from
realsense-ros (topics /camera/camera/...) plays with realsense_topics:=true.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, GroupAction, IncludeLaunchDescription
from launch.conditions import IfCondition, UnlessCondition
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription

# slam.launch.py topic arguments for a bag written by `mmdslam convert` (the tracker's
# defaults) and for one recorded from realsense-ros (doubled namespace).
CONVERTED_TOPICS = {
    'color_topic': '/camera/color/image_raw',
    'depth_topic': '/camera/aligned_depth_to_color/image_raw',
    'camera_info_topic': '/camera/color/camera_info',
}
REALSENSE_TOPICS = {
    'color_topic': '/camera/camera/color/image_raw',
    'depth_topic': '/camera/camera/aligned_depth_to_color/image_raw',
    'camera_info_topic': '/camera/camera/color/camera_info',
}


def _slam(topics, condition):
    share = get_package_share_directory('mmdslam_ros')
    return GroupAction([IncludeLaunchDescription(
        PythonLaunchDescriptionSource(os.path.join(share, 'launch', 'slam.launch.py')),
        launch_arguments={**topics, 'use_sim_time': 'true',
                          'sensor_qos': 'false',
                          'rviz': LaunchConfiguration('rviz')}.items())],
        condition=condition)


def generate_launch_description():
    """Return the replayer (with /clock) and the SLAM nodes on sim time."""
    args = [DeclareLaunchArgument('bag', description='rosbag2 folder or .mcap / .db3 file'),
            DeclareLaunchArgument('rate', default_value='1.0',
                                  description='speed relative to the recording'),
            DeclareLaunchArgument('rviz', default_value='false', description='start RViz'),
            DeclareLaunchArgument('realsense_topics', default_value='false',
                                  description='the bag has realsense-ros topic names')]
    replay = Node(package='mmdslam_ros', executable='replay', name='replay', output='screen',
                  arguments=[LaunchConfiguration('bag'), '--clock', '--rate',
                             LaunchConfiguration('rate'), '--wait-subscribers', '3'])
    realsense = LaunchConfiguration('realsense_topics')
    return LaunchDescription([*args, _slam(CONVERTED_TOPICS, UnlessCondition(realsense)),
                              _slam(REALSENSE_TOPICS, IfCondition(realsense)), replay])
