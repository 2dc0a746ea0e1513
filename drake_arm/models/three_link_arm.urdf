<?xml version="1.0"?>
<!--
  A small spatial 3-DOF arm: a base yaw joint about z, then a shoulder and an
  elbow that pitch about y, on a pedestal welded to the world.

  Pose q = 0: the arm stands straight UP (+z), the upper arm and the forearm in
  line, as the paper's two-link arm (an unstable equilibrium under gravity -z).
  Positive shoulder / elbow angles tilt the arm towards +x of the turret's frame
  (right-hand rule about +y); positive yaw turns the turret about +z.

  Heights at q = 0: pedestal top (yaw joint) z = 0.10 m, shoulder z = 0.20 m,
  elbow z = 0.65 m, tool point (the forearm's tip) z = 1.05 m.

  Inertias: 6061 aluminium, rho = 2700 kg/m^3; every body is a uniform
  cylinder along its own z axis, with its centre of mass at mid-length.
    solid cylinder, radius r, length h:
      m = rho * pi * r^2 * h
      Ixx = Iyy = m * (3 r^2 + h^2) / 12,   Izz = m * r^2 / 2
    hollow cylinder (tube), outer radius ro, inner radius ri, length L:
      m = rho * pi * (ro^2 - ri^2) * L
      Ixx = Iyy = m * (3 (ro^2 + ri^2) + L^2) / 12,   Izz = m * (ro^2 + ri^2) / 2
  (inertias about the centre of mass, in the link frame; values rounded to 4
  significant digits)
    base_link  pedestal, solid,  r = 0.07 m,  h = 0.10 m:  m = 4.156 kg
    turret     solid,            r = 0.05 m,  h = 0.10 m:  m = 2.121 kg
    upper_arm  tube, ro = 0.035 m, ri = 0.028 m, L = 0.45 m:  m = 1.683 kg
    forearm    tube, ro = 0.032 m, ri = 0.026 m, L = 0.40 m:  m = 1.181 kg
  The motors and gearboxes are not modelled as separate masses.

  Joint limits (a small harmonic-drive arm):
    base_yaw  +-170 deg (+-2.9671 rad), 15 N*m, 3.0 rad/s, damping 0.10 N*m*s/rad
    shoulder  +-110 deg (+-1.9199 rad), 30 N*m, 2.5 rad/s, damping 0.10 N*m*s/rad
    elbow     +-150 deg (+-2.6180 rad), 10 N*m, 3.5 rad/s, damping 0.05 N*m*s/rad
  Holding torques (g = 9.81 m/s^2) are largest with the arm horizontal:
    shoulder g * (m_upper * 0.225 + m_fore * (0.45 + 0.20)) = 11.24 N*m  (limit 30: 2.7x)
    elbow    g * m_fore * 0.20                               =  2.32 N*m  (limit 10: 4.3x)
  and the yaw axis is vertical (no gravity torque), so the arm can hold
  itself still in any pose with margin to accelerate.
-->
<robot name="three_link_arm">
  <material name="pedestal_grey"><color rgba="0.30 0.30 0.33 1"/></material>
  <material name="turret_dark"><color rgba="0.12 0.12 0.14 1"/></material>
  <material name="aluminium"><color rgba="0.75 0.77 0.80 1"/></material>
  <material name="joint_blue"><color rgba="0.20 0.45 0.80 1"/></material>
  <material name="tool_orange"><color rgba="0.95 0.55 0.10 1"/></material>

  <link name="world"/>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="4.156"/>
      <inertia ixx="0.008555" ixy="0" ixz="0" iyy="0.008555" iyz="0" izz="0.01018"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder length="0.10" radius="0.07"/></geometry>
      <material name="pedestal_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.005" rpy="0 0 0"/>
      <geometry><box size="0.24 0.24 0.01"/></geometry>
      <material name="pedestal_grey"/>
    </visual>
  </link>
  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="turret">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="2.121"/>
      <inertia ixx="0.003093" ixy="0" ixz="0" iyy="0.003093" iyz="0" izz="0.002651"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder length="0.10" radius="0.05"/></geometry>
      <material name="turret_dark"/>
    </visual>
  </link>
  <joint name="base_yaw" type="revolute">
    <parent link="base_link"/>
    <child link="turret"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" effort="15" velocity="3.0"/>
    <dynamics damping="0.10" friction="0"/>
  </joint>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.225" rpy="0 0 0"/>
      <mass value="1.683"/>
      <inertia ixx="0.02925" ixy="0" ixz="0" iyy="0.02925" iyz="0" izz="0.001691"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.225" rpy="0 0 0"/>
      <geometry><cylinder length="0.45" radius="0.035"/></geometry>
      <material name="aluminium"/>
    </visual>
    <visual>
      <!-- the shoulder's housing, along the joint axis (y) -->
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder length="0.11" radius="0.05"/></geometry>
      <material name="joint_blue"/>
    </visual>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="turret"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.9199" upper="1.9199" effort="30" velocity="2.5"/>
    <dynamics damping="0.10" friction="0"/>
  </joint>

  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0.20" rpy="0 0 0"/>
      <mass value="1.181"/>
      <inertia ixx="0.01625" ixy="0" ixz="0" iyy="0.01625" iyz="0" izz="0.001004"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.20" rpy="0 0 0"/>
      <geometry><cylinder length="0.40" radius="0.032"/></geometry>
      <material name="aluminium"/>
    </visual>
    <visual>
      <!-- the elbow's housing, along the joint axis (y) -->
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder length="0.09" radius="0.042"/></geometry>
      <material name="joint_blue"/>
    </visual>
    <visual>
      <!-- the tool point -->
      <origin xyz="0 0 0.40" rpy="0 0 0"/>
      <geometry><sphere radius="0.035"/></geometry>
      <material name="tool_orange"/>
    </visual>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 0.45" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6180" upper="2.6180" effort="10" velocity="3.5"/>
    <dynamics damping="0.05" friction="0"/>
  </joint>

  <!-- the tool point, a frame without mass at the forearm's tip -->
  <link name="tool"/>
  <joint name="tool_weld" type="fixed">
    <parent link="forearm"/>
    <child link="tool"/>
    <origin xyz="0 0 0.40" rpy="0 0 0"/>
  </joint>

  <transmission type="SimpleTransmission" name="base_yaw_trans">
    <actuator name="base_yaw_motor"/>
    <joint name="base_yaw"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission type="SimpleTransmission" name="shoulder_trans">
    <actuator name="shoulder_motor"/>
    <joint name="shoulder"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission type="SimpleTransmission" name="elbow_trans">
    <actuator name="elbow_motor"/>
    <joint name="elbow"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
</robot>
