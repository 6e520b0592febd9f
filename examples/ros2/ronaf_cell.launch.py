"""Launch the ronaf side of a ros2_control cell over rmw_zenoh (docs/ROS2.md).

Start the zenoh router first (``ros2 run rmw_zenoh_cpp rmw_zenohd``) and the robot's own
ros2_control bringup with examples/ros2/controllers.yaml; then

    RMW_IMPLEMENTATION=rmw_zenoh_cpp ros2 launch examples/ros2/ronaf_cell.launch.py plan:=/path/to/plan

spawns the three controllers and runs ``ronaf serve`` on the ros2 profile with that plan loaded.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, ThisLaunchFileDirectory
from launch_ros.actions import Node


def generate_launch_description():
    plan = LaunchConfiguration("plan")
    router = LaunchConfiguration("router")
    spawners = [Node(package="controller_manager", executable="spawner", arguments=[name], output="screen")
                for name in ("joint_state_broadcaster", "force_torque_sensor_broadcaster", "forward_position_controller")]
    serve = ExecuteProcess(cmd=["ronaf", "serve", "--config", PathJoinSubstitution([ThisLaunchFileDirectory(), "ronaf.toml"]),
                                "--connect", router, "--plan", plan, "--record", "run.mcap"], output="screen")
    return LaunchDescription([
        DeclareLaunchArgument("plan", description="a plan directory from ronaf plan"),
        DeclareLaunchArgument("router", default_value="tcp/127.0.0.1:7447", description="the rmw_zenoh router"),
        *spawners, serve])
