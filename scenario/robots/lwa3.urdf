<?xml version="1.0"?>
<!-- A Schunk LWA3-like 7-DOF arm written for this project: alternating z/y joint axes,
     shoulder 0.30 m above the base, upper arm 0.33 m, forearm 0.28 m, wrist to flange 0.17 m;
     module masses 3.6/3.6/2.0/2.0/1.2/1.2/0.6 kg (representative of PRL 120/100/80/60 modules);
     joint torque limits 370/370/176/176/41.6/20.1/9.6 N m. See docs/ROBOTS.md. -->
<robot name="lwa3">
  <link name="base"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="370" velocity="1.2"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="3.6"/>
      <inertia ixx="0.00525" ixy="0" ixz="0" iyy="0.00525" iyz="0" izz="0.0045"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="370" velocity="1.2"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0.165"/>
      <mass value="3.6"/>
      <inertia ixx="0.03492" ixy="0" ixz="0" iyy="0.03492" iyz="0" izz="0.0045"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="176" velocity="1.5"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="2.0"/>
      <inertia ixx="0.00246667" ixy="0" ixz="0" iyy="0.00246667" iyz="0" izz="0.0016"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.33" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="176" velocity="1.5"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0 0.14"/>
      <mass value="2.0"/>
      <inertia ixx="0.0138667" ixy="0" ixz="0" iyy="0.0138667" iyz="0" izz="0.0016"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="41.6" velocity="2.0"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="1.2"/>
      <inertia ixx="0.00148" ixy="0" ixz="0" iyy="0.00148" iyz="0" izz="0.00096"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.28" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="20.1" velocity="2.0"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0.085"/>
      <mass value="1.2"/>
      <inertia ixx="0.00337" ixy="0" ixz="0" iyy="0.00337" iyz="0" izz="0.00096"/>
    </inertial>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0 0.0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="9.6" velocity="2.5"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0 0 0.04"/>
      <mass value="0.6"/>
      <inertia ixx="0.00056" ixy="0" ixz="0" iyy="0.00056" iyz="0" izz="0.00048"/>
    </inertial>
  </link>
  <joint name="ee_joint" type="fixed">
    <parent link="link7"/>
    <child link="ee"/>
    <origin xyz="0 0 0.17"/>
  </joint>
  <link name="ee"/>
</robot>
