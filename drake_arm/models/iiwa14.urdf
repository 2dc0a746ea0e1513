<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 14 R820 (7 DOF), welded to the world at iiwa_link_0.

  Source of the physics: Drake's own description,
    github.com/RobotLocomotion/drake, commit 007f5fc9322b48985b40574638e0e6b5697668f7,
    manipulation/models/iiwa_description/urdf/iiwa14_primitive_collision.urdf
  (generated there from iiwa14_primitive_collision.urdf.xacro; BSD-3-Clause).
  Copied from it unchanged: every link's <inertial> (mass, centre of mass,
  inertia), every joint's <origin>, <axis>, position limits (lower/upper),
  velocity limit, drake:acceleration limit and <dynamics damping="0.5">
  (N*m*s/rad, Drake's value for every joint), the joint and link names, the
  end-effector frames (iiwa_link_ee_kuka, iiwa_link_ee, iiwa_frame_ee) and
  the colours. The efforts 320, 320, 176, 176, 110, 40, 40 N*m are KUKA's
  data-sheet maximum torques, as in that file. (An older stored version of
  Drake's iiwa14_no_collision.urdf, commit 966464ebfb524ca78d7b360bb7ef50cc3c47b818,
  still has effort 300 and velocity 10 on every joint; the file above is the
  one with the data-sheet values.)

  Changed: the visual meshes (package://drake/...obj) are replaced by
  primitives so that the model parses and renders anywhere: for links 0-5 the
  cylinders of the source's primitive <collision> elements, for links 6 and 7
  (mesh collisions in the source) cylinders of our own; there are no collision
  elements. Orange shells on links 2, 4 and 6 (as Drake's *_orange.obj
  meshes), grey elsewhere. The source's root link "base" and its fixed joint
  are replaced by a weld of iiwa_link_0 to "world"; the Gazebo blocks and the
  self-collision capsule are dropped.

  Transmissions: one SimpleTransmission per joint, as in the source (mechanical
  reduction 1), with the ROS hardwareInterface EffortJointInterface instead of
  the source's PositionJointInterface (the controllers here command torques;
  Drake ignores the tag) and without the robotNamespace tag. The source gives no drake:rotor_inertia or drake:gear_ratio,
  so none is given here: the reflected rotor inertia is not modelled.

  q = 0 is the arm straight up (+z), all link frames' z axes along the arm's
  column.
-->
<robot xmlns:drake="http://drake.mit.edu" name="iiwa14">
  <material name="Grey"><color rgba="0.4 0.4 0.4 1.0"/></material>
  <material name="Silver"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="Orange"><color rgba="1.0 0.423529411765 0.0392156862745 1.0"/></material>

  <link name="world"/>
  <joint name="iiwa_base_weld" type="fixed">
    <parent link="world"/>
    <child link="iiwa_link_0"/>
    <origin rpy="0 0 0" xyz="0 0 0"/>
  </joint>

  <link name="iiwa_link_0">
    <inertial>
      <origin rpy="0 0 0" xyz="-0.1 0 0.07"/>
      <mass value="5"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="-0.015 0 0.07"/>
      <geometry><cylinder length="0.17" radius="0.139"/></geometry>
      <material name="Grey"/>
    </visual>
  </link>

  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin rpy="0 0 0" xyz="0 0 0.1575"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="8.57" effort="320" lower="-2.96705972839" upper="2.96705972839" velocity="1.4835298641951802"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_1">
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.03 0.12"/>
      <mass value="5.76"/>
      <inertia ixx="0.033" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0123"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 -0.014 0.14"/>
      <geometry><cylinder length="0.29" radius="0.101"/></geometry>
      <material name="Grey"/>
    </visual>
  </link>

  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin rpy="1.570796326794897   0 3.141592653589793" xyz="0 0 0.2025"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="8.57" effort="320" lower="-2.09439510239" upper="2.09439510239" velocity="1.4835298641951802"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_2">
    <inertial>
      <origin rpy="0 0 0" xyz="0.0003 0.059 0.042"/>
      <mass value="6.35"/>
      <inertia ixx="0.0305" ixy="0" ixz="0" iyy="0.0304" iyz="0" izz="0.011"/>
    </inertial>
    <visual>
      <origin rpy="1.570796326794897 0 0" xyz="0 0.056 0.035"/>
      <geometry><cylinder length="0.29" radius="0.101"/></geometry>
      <material name="Orange"/>
    </visual>
  </link>

  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin rpy="1.570796326794897 0 3.141592653589793" xyz="0 0.2045 0"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="8.74" effort="176" lower="-2.96705972839" upper="2.96705972839" velocity="1.7453292519943295"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_3">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.03 0.13"/>
      <mass value="3.5"/>
      <inertia ixx="0.025" ixy="0" ixz="0" iyy="0.0238" iyz="0" izz="0.0076"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0.025 0.137"/>
      <geometry><cylinder length="0.29" radius="0.092"/></geometry>
      <material name="Grey"/>
    </visual>
    <visual>
      <!-- the silver band below joint 4 -->
      <origin rpy="0 0 0" xyz="0 0 0.2"/>
      <geometry><cylinder length="0.02" radius="0.094"/></geometry>
      <material name="Silver"/>
    </visual>
  </link>

  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin rpy="1.570796326794897 0 0" xyz="0 0 0.2155"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="11.36" effort="176" lower="-2.09439510239" upper="2.09439510239" velocity="1.3089969389957472"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_4">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.067 0.034"/>
      <mass value="3.5"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.0164" iyz="0" izz="0.006"/>
    </inertial>
    <visual>
      <origin rpy="1.570796326794897 0 0" xyz="0 0.056 0.025"/>
      <geometry><cylinder length="0.25" radius="0.092"/></geometry>
      <material name="Orange"/>
    </visual>
  </link>

  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin rpy="-1.570796326794897 3.141592653589793 0" xyz="0 0.1845 0"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="12.23" effort="110" lower="-2.96705972839" upper="2.96705972839" velocity="2.2689280275926285"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_5">
    <inertial>
      <origin rpy="0 0 0" xyz="0.0001 0.021 0.076"/>
      <mass value="3.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.00449"/>
    </inertial>
    <visual>
      <origin rpy="-0.3 0 0" xyz="0 0.03 0.13"/>
      <geometry><cylinder length="0.29" radius="0.07"/></geometry>
      <material name="Grey"/>
    </visual>
  </link>

  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin rpy="1.570796326794897 0 0" xyz="0 0 0.2155"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="15.72" effort="40" lower="-2.09439510239" upper="2.09439510239" velocity="2.356194490192345"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_6">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.0006 0.0004"/>
      <mass value="1.8"/>
      <inertia ixx="0.0049" ixy="0" ixz="0" iyy="0.0047" iyz="0" izz="0.0036"/>
    </inertial>
    <visual>
      <!-- the wrist housing, along joint 6's axis (z) -->
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <geometry><cylinder length="0.13" radius="0.065"/></geometry>
      <material name="Orange"/>
    </visual>
    <visual>
      <!-- towards joint 7, along y -->
      <origin rpy="1.570796326794897 0 0" xyz="0 0.04 0"/>
      <geometry><cylinder length="0.08" radius="0.055"/></geometry>
      <material name="Orange"/>
    </visual>
  </link>

  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin rpy="-1.570796326794897 3.141592653589793 0" xyz="0 0.081 0"/>
    <axis xyz="0 0 1"/>
    <limit drake:acceleration="15.72" effort="40" lower="-3.05432619099" upper="3.05432619099" velocity="2.356194490192345"/>
    <dynamics damping="0.5"/>
  </joint>
  <link name="iiwa_link_7">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <mass value="1.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <!-- the media flange -->
      <origin rpy="0 0 0" xyz="0 0 0.0225"/>
      <geometry><cylinder length="0.045" radius="0.045"/></geometry>
      <material name="Grey"/>
    </visual>
  </link>

  <joint name="iiwa_joint_ee" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="iiwa_link_ee_kuka"/>
    <origin rpy="3.141592653589793 3.141592653589793 3.141592653589793" xyz="0 0 0.045"/>
  </joint>
  <link name="iiwa_link_ee_kuka"/>
  <joint name="tool0_joint" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="iiwa_link_ee"/>
    <origin rpy="0 -1.570796326794897 0" xyz="0 0 0.045"/>
  </joint>
  <link name="iiwa_link_ee"/>
  <frame link="iiwa_link_ee" name="iiwa_frame_ee" rpy="3.141592653589793 0 1.570796326794897" xyz="0.09 0 0"/>

  <transmission name="iiwa_tran_1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_1"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_tran_2">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_2"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_2"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_tran_3">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_3"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_3"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_tran_4">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_4"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_4"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_tran_5">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_5"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_5"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_tran_6">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_6"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_6"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_tran_7">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_7"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_motor_7"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
</robot>
