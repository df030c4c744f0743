"""Launch the rmw_zenoh router and the gpcd denoiser next to it.

    ros2 launch deploy/ros2/gpcd_launch.py                          # router + gpcd
    ros2 launch deploy/ros2/gpcd_launch.py input:=/lidar/points output:=/lidar/points_clean
    ros2 launch deploy/ros2/gpcd_launch.py start_router:=false router:=tcp/10.0.0.2:7447

gpcd is not a ROS package: it runs as a plain process (`gpcd` on PATH, or `gpcd:=/path`)
with deploy/ros2/gpcd-ros2.toml, a ROS 2 PointCloud2 stream on the router's zenoh network.
It subscribes to `input` and publishes the denoised cloud on `output` for nodes using
RMW_IMPLEMENTATION=rmw_zenoh_cpp. As an embedded zenoh peer it keeps retrying until the
router is up, and it is respawned if it exits. Its stats: `gpcd daemon --query-stats`, or
http://127.0.0.1:9464/metrics (/healthz, /readyz).
"""

import os

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition
from launch.substitutions import EnvironmentVariable, LaunchConfiguration
from launch_ros.actions import Node

HERE = os.path.dirname(os.path.abspath(__file__))


def generate_launch_description():
    args = [
        DeclareLaunchArgument(
            "gpcd", default_value="gpcd", description="the gpcd executable"
        ),
        DeclareLaunchArgument(
            "config",
            default_value=os.path.join(HERE, "gpcd-ros2.toml"),
            description="gpcd daemon config (every key: config/daemon.toml)",
        ),
        DeclareLaunchArgument(
            "start_router",
            default_value="true",
            description="start rmw_zenohd here (false: one already runs)",
        ),
        DeclareLaunchArgument(
            "router",
            default_value="tcp/127.0.0.1:7447",
            description="zenoh endpoint of the rmw_zenoh router",
        ),
        DeclareLaunchArgument(
            "input", default_value="/points_raw", description="PointCloud2 topic in"
        ),
        DeclareLaunchArgument(
            "output",
            default_value="/points_denoised",
            description="PointCloud2 topic out",
        ),
        DeclareLaunchArgument(
            "log_format", default_value="text", description="gpcd logs: text or json"
        ),
    ]

    router = Node(
        package="rmw_zenoh_cpp",
        executable="rmw_zenohd",
        name="rmw_zenohd",
        output="screen",
        condition=IfCondition(LaunchConfiguration("start_router")),
    )

    gpcd = ExecuteProcess(
        name="gpcd",
        cmd=[
            LaunchConfiguration("gpcd"),
            "daemon",
            "--config",
            LaunchConfiguration("config"),
            "--connect",
            LaunchConfiguration("router"),
            "--set",
            ["stream.0.input=", LaunchConfiguration("input")],
            "--set",
            ["stream.0.output=", LaunchConfiguration("output")],
            "--set",
            ["stream.0.ros_domain=", EnvironmentVariable("ROS_DOMAIN_ID", default_value="0")],
            "--log-format",
            LaunchConfiguration("log_format"),
        ],
        additional_env={"GPCD_LOG": "info"},
        output="screen",
        respawn=True,
        respawn_delay=2.0,
        # SIGINT drains queued and in-flight frames (node.drain_timeout_ms) before exiting.
        sigterm_timeout="10",
    )

    return LaunchDescription(args + [router, gpcd])
