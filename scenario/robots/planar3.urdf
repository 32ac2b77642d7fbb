<?xml version="1.0"?>
<!-- 3-DOF planar arm of the paper (Fig. 2a): three revolute joints about z,
     links along x. Lengths 0.30/0.30/0.20 m, link masses 1.0/0.8/0.5 kg (aluminium tubes),
     the motors of joints 2 and 3 (0.5 kg each) at the ends of links 1 and 2, and an F/T
     sensor with handle (1.0 kg) at the end effector. Chosen for this project; see
     docs/ROBOTS.md. -->
<robot name="planar3">
  <link name="base"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8000" upper="2.8000" effort="30" velocity="3.0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.00045" ixy="0" ixz="0" iyy="0.007725" iyz="0" izz="0.007725"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8000" upper="2.8000" effort="30" velocity="3.0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00036" ixy="0" ixz="0" iyy="0.00618" iyz="0" izz="0.00618"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8000" upper="2.8000" effort="30" velocity="3.0"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.1 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.000225" ixy="0" ixz="0" iyy="0.00177917" iyz="0" izz="0.00177917"/>
    </inertial>
  </link>
  <joint name="motor2_mount" type="fixed">
    <parent link="link1"/>
    <child link="motor2"/>
    <origin xyz="0.3 0 0"/>
  </joint>
  <link name="motor2">
    <inertial>
      <mass value="0.5"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/>
    </inertial>
  </link>
  <joint name="motor3_mount" type="fixed">
    <parent link="link2"/>
    <child link="motor3"/>
    <origin xyz="0.3 0 0"/>
  </joint>
  <link name="motor3">
    <inertial>
      <mass value="0.5"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/>
    </inertial>
  </link>
  <joint name="ee_joint" type="fixed">
    <parent link="link3"/>
    <child link="ee"/>
    <origin xyz="0.2 0 0"/>
  </joint>
  <link name="ee">
    <inertial>
      <mass value="1.0"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0005"/>
    </inertial>
  </link>
</robot>
