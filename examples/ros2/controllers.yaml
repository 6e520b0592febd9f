# ros2_control controllers for a cell that ronaf drives (docs/ROS2.md): load them with the
# controller_manager of the robot's ros2_control bringup. Joint and sensor names are the RX90's in
# ronaf's URDF; use your hardware's, and the same in ronaf's [ros2] table.
controller_manager:
  ros__parameters:
    update_rate: 250  # Hz: the plan's cycle (4 ms)

    joint_state_broadcaster:
      type: joint_state_broadcaster/JointStateBroadcaster

    forward_position_controller:
      type: forward_command_controller/ForwardCommandController

    force_torque_sensor_broadcaster:
      type: force_torque_sensor_broadcaster/ForceTorqueSensorBroadcaster

forward_position_controller:
  ros__parameters:
    joints: [joint1, joint2, joint3, joint4, joint5, joint6]
    interface_name: position

force_torque_sensor_broadcaster:
  ros__parameters:
    sensor_name: ft_sensor
    frame_id: ft_sensor
