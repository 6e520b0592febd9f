<?xml version="1.0"?>
<robot name="staubli_rx90">
  <link name="base_link"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 -0 0.42" rpy="0 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.79252680319" upper="2.79252680319" velocity="6.2133721371" effort="350"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="26"/>
      <inertia ixx="0.0450667" ixy="0" ixz="0" iyy="0.0450667" iyz="0" izz="0.0624"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="0 -1.5707963267949 -1.5707963267949"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.39982772149" upper="2.39982772149" velocity="6.2133721371" effort="350"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.225 -0 0" rpy="0 0 0"/>
      <mass value="30"/>
      <inertia ixx="0.54225" ixy="0" ixz="0" iyy="0.54225" iyz="0" izz="0.072"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.45 -0 0" rpy="0 0 -1.5707963267949"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.48709418409" upper="2.48709418409" velocity="5.1661745859" effort="180"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0.225 1.37773e-17" rpy="0 0 0"/>
      <mass value="14"/>
      <inertia ixx="0.25305" ixy="0" ixz="0" iyy="0.25305" iyz="0" izz="0.0336"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0.45 2.75545529808e-17" rpy="-1.5707963267949 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.71238898038" upper="4.71238898038" velocity="7.13839664066" effort="50"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 -0 0" rpy="0 0 0"/>
      <mass value="6"/>
      <inertia ixx="0.0104" ixy="0" ixz="0" iyy="0.0104" iyz="0" izz="0.0144"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 -0 0" rpy="1.5707963267949 -0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.83259571459" upper="2.09439510239" velocity="8.37758040957" effort="50"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0.0425 2.60237e-18" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.00450521" ixy="0" ixz="0" iyy="0.00450521" iyz="0" izz="0.006"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0.085 5.20474889638e-18" rpy="1.5707963267949 1.22464679914735e-16 3.14159265358979"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.71238898038" upper="4.71238898038" velocity="19.6349540849" effort="30"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00138667" ixy="0" ixz="0" iyy="0.00138667" iyz="0" izz="0.00192"/>
    </inertial>
  </link>
</robot>
