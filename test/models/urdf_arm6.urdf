<?xml version="1.0"?>
<!-- Test model: a 6-DoF arm as a ROS description: <inertial>s, package:// meshes, no actuators. -->
<robot name="urdf_arm6">
  <link name="base_link">
    <inertial><origin xyz="0 0 0.02" rpy="0 0 0"/><mass value="3.0"/>
      <inertia ixx="0.0120" ixy="0" ixz="0" iyy="0.0156" iyz="0" izz="0.0096"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/base_link.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/base_link.stl"/></geometry></collision>
  </link>
  <link name="link1">
    <inertial><origin xyz="0 0 0.02" rpy="0 0 0"/><mass value="2.5"/>
      <inertia ixx="0.0100" ixy="0" ixz="0" iyy="0.0130" iyz="0" izz="0.0080"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/link1.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/link1.stl"/></geometry></collision>
  </link>
  <joint name="joint1" type="revolute"><parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="100" velocity="3"/>
    <dynamics damping="0.4"/></joint>
  <link name="link2">
    <inertial><origin xyz="0.05 0 0.02" rpy="0 0 0"/><mass value="2.0"/>
      <inertia ixx="0.0080" ixy="0" ixz="0" iyy="0.0104" iyz="0" izz="0.0064"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/link2.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/link2.stl"/></geometry></collision>
  </link>
  <joint name="joint2" type="revolute"><parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="100" velocity="3"/>
    <dynamics damping="0.4"/></joint>
  <link name="link3">
    <inertial><origin xyz="0.05 0 0.02" rpy="0 0 0"/><mass value="1.5"/>
      <inertia ixx="0.0060" ixy="0" ixz="0" iyy="0.0078" iyz="0" izz="0.0048"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/link3.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/link3.stl"/></geometry></collision>
  </link>
  <joint name="joint3" type="revolute"><parent link="link2"/><child link="link3"/>
    <origin xyz="0.35 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="100" velocity="3"/>
    <dynamics damping="0.4"/></joint>
  <link name="link4">
    <inertial><origin xyz="0.05 0 0.02" rpy="0 0 0"/><mass value="0.8"/>
      <inertia ixx="0.0032" ixy="0" ixz="0" iyy="0.0042" iyz="0" izz="0.0026"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/link4.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/link4.stl"/></geometry></collision>
  </link>
  <joint name="joint4" type="revolute"><parent link="link3"/><child link="link4"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-3" upper="3" effort="100" velocity="3"/>
    <dynamics damping="0.4"/></joint>
  <link name="link5">
    <inertial><origin xyz="0.05 0 0.02" rpy="0 0 0"/><mass value="0.6"/>
      <inertia ixx="0.0024" ixy="0" ixz="0" iyy="0.0031" iyz="0" izz="0.0019"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/link5.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/link5.stl"/></geometry></collision>
  </link>
  <joint name="joint5" type="revolute"><parent link="link4"/><child link="link5"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="100" velocity="3"/>
    <dynamics damping="0.4"/></joint>
  <link name="link6">
    <inertial><origin xyz="0.05 0 0.02" rpy="0 0 0"/><mass value="0.3"/>
      <inertia ixx="0.0012" ixy="0" ixz="0" iyy="0.0016" iyz="0" izz="0.0010"/></inertial>
    <visual><geometry><mesh filename="package://urdf_arm_description/meshes/link6.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://urdf_arm_description/meshes/link6.stl"/></geometry></collision>
  </link>
  <joint name="joint6" type="revolute"><parent link="link5"/><child link="link6"/>
    <origin xyz="0.06 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-3" upper="3" effort="100" velocity="3"/>
    <dynamics damping="0.4"/></joint>
  <link name="tool0"/>
  <joint name="tool_fixed" type="fixed"><parent link="link6"/><child link="tool0"/><origin xyz="0.05 0 0"/></joint>
</robot>
