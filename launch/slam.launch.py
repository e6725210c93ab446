"""Tracker and mapper nodes with the shipped parameter files.

    ros2 launch mmdslam_ros slam.launch.py [use_sim_time:=true] [rviz:=true]
        [color_topic:=... depth_topic:=... camera_info_topic:=...]
        [base_frame:=base_link publish_camera_tf:=true]

The parameter files default to the installed config/tracker.yaml and config/mapper.yaml;
the arguments in ARGUMENTS override their parameters on top of them. Both nodes share `namespace`,
so the keyframe topics (keyframe/*) connect them there.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription

# name -> (default, description); the topic and frame defaults are the node parameters'.
ARGUMENTS = {
    'namespace': ('', 'namespace of both nodes (and of their keyframe topics)'),
    'use_sim_time': ('false', 'follow /clock (true with a bag replayed with --clock)'),
    'tracker_params': (None, 'tracker parameter YAML (default: the installed tracker.yaml)'),
    'mapper_params': (None, 'mapper parameter YAML (default: the installed mapper.yaml)'),
    'color_topic': ('/camera/color/image_raw', 'colour image topic'),
    'depth_topic': ('/camera/aligned_depth_to_color/image_raw', 'depth aligned to colour'),
    'camera_info_topic': ('/camera/color/camera_info', 'camera_info of the colour image'),
    'sensor_qos': ('true', 'best-effort sensor QoS on the inputs (false: reliable)'),
    'map_frame': ('map', 'REP 105 map frame'),
    'odom_frame': ('odom', 'REP 105 odom frame'),
    'base_frame': ('base_link', 'robot body frame'),
    'camera_optical_frame': ('camera_color_optical_frame', 'colour camera optical frame'),
    'publish_tf': ('true', 'broadcast map -> odom -> base (needs tf2_ros)'),
    'publish_camera_tf': ('true', 'publish base -> camera from base_to_camera_* '
                          '(false: read it from TF, e.g. a robot description)'),
    'tracker_output_dir': ('results/tracker', 'where the tracker ~/save_map writes'),
    'mapper_output_dir': ('results/mapper', 'where the mapper ~/save_map writes map.ply'),
    'rviz': ('false', 'start RViz with the shipped mmdslam.rviz'),
}
BOOLS = {'use_sim_time', 'sensor_qos', 'publish_tf', 'publish_camera_tf'}


def _param(name):
    value_type = bool if name in BOOLS else str
    return ParameterValue(LaunchConfiguration(name), value_type=value_type)


def generate_launch_description():
    """Return the tracker, the mapper and (optionally) RViz."""
    share = get_package_share_directory('mmdslam_ros')
    files = {'tracker_params': os.path.join(share, 'config', 'tracker.yaml'),
             'mapper_params': os.path.join(share, 'config', 'mapper.yaml')}
    rviz_config = os.path.join(share, 'rviz', 'mmdslam.rviz')
    args = [DeclareLaunchArgument(name, default_value=files.get(name, default),
                                  description=text)
            for name, (default, text) in ARGUMENTS.items()]
    tracker = Node(
        package='mmdslam_ros', executable='tracker', name='tracker', output='screen',
        namespace=LaunchConfiguration('namespace'),
        parameters=[LaunchConfiguration('tracker_params'), {
            'use_sim_time': _param('use_sim_time'),
            'color_topic': _param('color_topic'),
            'depth_topic': _param('depth_topic'),
            'camera_info_topic': _param('camera_info_topic'),
            'sensor_qos': _param('sensor_qos'),
            'map_frame': _param('map_frame'),
            'odom_frame': _param('odom_frame'),
            'base_frame': _param('base_frame'),
            'camera_optical_frame': _param('camera_optical_frame'),
            'publish_tf': _param('publish_tf'),
            'publish_camera_tf': _param('publish_camera_tf'),
            'output_dir': _param('tracker_output_dir'),
        }])
    mapper = Node(
        package='mmdslam_ros', executable='mapper', name='mapper', output='screen',
        namespace=LaunchConfiguration('namespace'),
        parameters=[LaunchConfiguration('mapper_params'), {
            'use_sim_time': _param('use_sim_time'),
            'output_dir': _param('mapper_output_dir'),
        }])
    rviz = Node(
        package='rviz2', executable='rviz2', name='rviz2', output='screen',
        arguments=['-d', rviz_config],
        parameters=[{'use_sim_time': _param('use_sim_time')}],
        condition=IfCondition(LaunchConfiguration('rviz')))
    return LaunchDescription([*args, tracker, mapper, rviz])
