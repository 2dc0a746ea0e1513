<?xml version="1.0"?>
<!--
  Makes this folder the ROS-style package "drake_arm", so that Drake resolves
  package://drake_arm/<file> here once the PackageMap knows it
  (drake_arm.resources.AddDrakeArmPackage).
-->
<package format="2">
  <name>drake_arm</name>
  <version>0.1.0</version>
  <description>The robot arm models shipped with drake-arm (URDF, primitives only).</description>
  <maintainer email="drake-arm@example.invalid">drake-arm</maintainer>
  <license>BSD-3-Clause</license>
</package>
