"""ROS 2 launch file: the semradiff node and rviz2 showing its clouds.

    ros2 launch targets/ros2/launch/semradiff.launch.py \
        params:=targets/ros2/params.yaml semradiff_ros2:=target/release/semradiff-ros2

The node is a plain executable (it is not built by colcon), so it is
started with ExecuteProcess; the semradiff_msgs package must be built and
sourced for `ros2 topic echo /semradiff/cube` (targets/ros2/README.md).
"""

import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

HERE = os.path.dirname(os.path.abspath(__file__))


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("params", default_value=os.path.join(HERE, "..", "params.yaml")),
        DeclareLaunchArgument("semradiff_ros2", default_value="semradiff-ros2"),
        DeclareLaunchArgument("rviz_config", default_value=os.path.join(HERE, "..", "rviz", "semradiff.rviz")),
        ExecuteProcess(
            cmd=[LaunchConfiguration("semradiff_ros2"), "node", "--params", LaunchConfiguration("params")],
            output="screen",
            sigterm_timeout="10",
        ),
        Node(package="rviz2", executable="rviz2", arguments=["-d", LaunchConfiguration("rviz_config")]),
    ])
