"""An Intel RealSense (realsense2_camera) with aligned depth at 640x480, plus SLAM.

    ros2 launch mmdslam_ros realsense.launch.py [rviz:=true] [serial_no:=...]

Starts realsense2_camera's rs_launch.py with colour and depth at 640x480, depth aligned
to colour and the two streams synchronised, then slam.launch.py on its topics. The
driver (realsense-ros 4.x) names its node /camera/camera, so the topics carry the
namespace twice; its own TF (camera_link -> camera_color_optical_frame) is the camera
extrinsic, so the tracker's base frame is camera_link and it reads the optical frame
from TF instead of publishing one. Put the camera on a robot by publishing
base_link -> camera_link (robot description) and passing base_frame:=base_link.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration

from launch import LaunchDescription

CAMERA_NAMESPACE = 'camera'
CAMERA_NAME = 'camera'
PREFIX = f'/{CAMERA_NAMESPACE}/{CAMERA_NAME}'

# realsense2_camera rs_launch.py arguments.
CAMERA_ARGUMENTS = {
    'camera_namespace': CAMERA_NAMESPACE,
    'camera_name': CAMERA_NAME,
    'rgb_camera.color_profile': '640x480x30',
    'depth_module.depth_profile': '640x480x30',
    'align_depth.enable': 'true',
    'enable_sync': 'true',
    'enable_infra1': 'false',
    'enable_infra2': 'false',
    'pointcloud.enable': 'false',
}

# slam.launch.py arguments: the driver's topics and frames.
SLAM_ARGUMENTS = {
    'color_topic': f'{PREFIX}/color/image_raw',
    'depth_topic': f'{PREFIX}/aligned_depth_to_color/image_raw',
    'camera_info_topic': f'{PREFIX}/color/camera_info',
    'camera_optical_frame': f'{CAMERA_NAME}_color_optical_frame',
    'publish_camera_tf': 'false',
}


def generate_launch_description():
    """Return the camera driver and the SLAM nodes."""
    args = [DeclareLaunchArgument('serial_no', default_value="''",
                                  description='camera serial number (empty: the first found)'),
            DeclareLaunchArgument('base_frame', default_value=f'{CAMERA_NAME}_link',
                                  description='robot body frame (camera_link: the camera)'),
            DeclareLaunchArgument('rviz', default_value='false', description='start RViz'),
            DeclareLaunchArgument('use_sim_time', default_value='false',
                                  description='follow /clock')]
    camera = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(os.path.join(
            get_package_share_directory('realsense2_camera'), 'launch', 'rs_launch.py')),
        launch_arguments={**CAMERA_ARGUMENTS,
                          'serial_no': LaunchConfiguration('serial_no')}.items())
    slam = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(os.path.join(
            get_package_share_directory('mmdslam_ros'), 'launch', 'slam.launch.py')),
        launch_arguments={**SLAM_ARGUMENTS,
                          'base_frame': LaunchConfiguration('base_frame'),
                          'rviz': LaunchConfiguration('rviz'),
                          'use_sim_time': LaunchConfiguration('use_sim_time')}.items())
    return LaunchDescription([*args, camera, slam])
