<?xml version="1.0"?>
<!-- A UR5-like arm for durablevs simulations, written for this project (not derived from any other URDF).

Kinematics: the standard Denavit-Hartenberg parameters of the UR5 published by Universal Robots,
"DH parameters for calculations of kinematics and dynamics" (universal-robots.com, support article):
  d1=0.089159  a2=-0.425  a3=-0.39225  d4=0.10915  d5=0.09465  d6=0.0823  (metres)
  alpha = [pi/2, 0, 0, pi/2, -pi/2, 0]
Standard DH: T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i). Link "link_i" is DH frame i-1 turned by q_i
about its z axis, so joint i+1 sits at origin xyz=(a_i, 0, d_i), rpy=(alpha_i, 0, 0) in link_i, and the fixed
joint to "tool0" is the last DH row: tool0 is DH frame 6 (the flange). Shapes are plain cylinders along the
DH segments; they are for rendering only (no collision shapes, nominal inertias).
-->
<robot name="ur5_dh">
  <material name="ur_grey"><color rgba="0.72 0.74 0.78 1"/></material>
  <material name="ur_blue"><color rgba="0.25 0.42 0.62 1"/></material>
  <material name="ur_dark"><color rgba="0.2 0.2 0.22 1"/></material>
  <link name="base_link">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0.03" rpy="0 0 0"/><geometry><cylinder radius="0.075" length="0.06"/></geometry><material name="ur_dark"/></visual>
  </link>
  <link name="link1">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.14"/></geometry><material name="ur_dark"/></visual>
    <visual><origin xyz="0 0 0.0445795" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.089159"/></geometry><material name="ur_grey"/></visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.15"/>
  </joint>
  <link name="link2">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.14"/></geometry><material name="ur_blue"/></visual>
    <visual><origin xyz="-0.2125 0 0" rpy="0 1.5707963268 0"/><geometry><cylinder radius="0.045" length="0.425"/></geometry><material name="ur_grey"/></visual>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.089159" rpy="1.5707963268 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.15"/>
  </joint>
  <link name="link3">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.12"/></geometry><material name="ur_blue"/></visual>
    <visual><origin xyz="-0.196125 0 0" rpy="0 1.5707963268 0"/><geometry><cylinder radius="0.038" length="0.39225"/></geometry><material name="ur_grey"/></visual>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.14159265" upper="3.14159265" effort="150" velocity="3.15"/>
  </joint>
  <link name="link4">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry><material name="ur_dark"/></visual>
    <visual><origin xyz="0 0 0.054575" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.10915"/></geometry><material name="ur_grey"/></visual>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="-0.39225 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.15"/>
  </joint>
  <link name="link5">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry><material name="ur_dark"/></visual>
    <visual><origin xyz="0 0 0.047325" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.09465"/></geometry><material name="ur_grey"/></visual>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/><child link="link5"/>
    <origin xyz="0 0 0.10915" rpy="1.5707963268 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.15"/>
  </joint>
  <link name="link6">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.11"/></geometry><material name="ur_dark"/></visual>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/><child link="link6"/>
    <origin xyz="0 0 0.09465" rpy="-1.5707963268 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.15"/>
  </joint>
  <link name="tool0">
    <inertial><mass value="0.1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 -0.01" rpy="0 0 0"/><geometry><cylinder radius="0.032" length="0.02"/></geometry><material name="ur_dark"/></visual>
  </link>
  <joint name="tool0_fixed" type="fixed">
    <parent link="link6"/><child link="tool0"/>
    <origin xyz="0 0 0.0823" rpy="0 0 0"/>
  </joint>
</robot>
