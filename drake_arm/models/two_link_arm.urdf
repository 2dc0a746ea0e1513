<?xml version="1.0"?>
<!--
  The paper's planar two-link arm (Table 1): two massless links of 1 m with
  point masses of 1 kg at their ends, revolute (unlimited) shoulder and elbow about +y,
  moving in the world's x-z plane. At q = 0 both links point straight up
  (+z), so gravity (-z) makes the origin an unstable equilibrium; positive
  angles rotate the arm towards +x. Must agree with drake_arm.ArmParams().
  The paper's |θ| ≤ π bound is a controller constraint, not a mechanical
  stop, so the joints are "continuous" (no position limit).
-->
<robot name="two_link_arm">
  <material name="frame_grey"><color rgba="0.35 0.35 0.38 1"/></material>
  <material name="link_blue"><color rgba="0.20 0.45 0.80 1"/></material>
  <material name="joint_dark"><color rgba="0.10 0.10 0.12 1"/></material>
  <material name="mass_orange"><color rgba="0.95 0.55 0.10 1"/></material>

  <link name="world"/>

  <link name="base">
    <visual>
      <origin xyz="0 0 -0.1" rpy="0 0 0"/>
      <geometry><box size="0.3 0.2 0.2"/></geometry>
      <material name="frame_grey"/>
    </visual>
  </link>
  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="link1">
    <!-- Point mass M1 at the elbow. Zero rotational inertia: a point. -->
    <inertial>
      <origin xyz="0 0 1.0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <geometry><cylinder length="1.0" radius="0.03"/></geometry>
      <material name="link_blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder length="0.12" radius="0.06"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <visual>
      <origin xyz="0 0 1.0" rpy="0 0 0"/>
      <geometry><sphere radius="0.08"/></geometry>
      <material name="mass_orange"/>
    </visual>
  </link>
  <joint name="shoulder" type="continuous">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="20" velocity="10"/>
  </joint>

  <link name="link2">
    <!-- Point mass M2 at the end effector. -->
    <inertial>
      <origin xyz="0 0 1.0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <geometry><cylinder length="1.0" radius="0.025"/></geometry>
      <material name="link_blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder length="0.1" radius="0.05"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <visual>
      <origin xyz="0 0 1.0" rpy="0 0 0"/>
      <geometry><sphere radius="0.08"/></geometry>
      <material name="mass_orange"/>
    </visual>
  </link>
  <joint name="elbow" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 1.0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="20" velocity="10"/>
  </joint>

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
