# The PID on the 3-DOF arm's task of three_link_arm.yaml, sampled at 5 ms.
name: three_link_pid
model: package://drake_arm/three_link_arm.urdf
controller: !PidSpec
  kp: [150.0, 300.0, 100.0]
  ki: [20.0, 50.0, 20.0]
  kd: [10.0, 20.0, 5.0]
  dt: 0.005
reference:
  offset: [0.0, 0.4, 0.6]
  amplitude: [0.6, 0.3, 0.4]
  frequency: [0.5, 0.7, 0.9]
  phase: 1.5707963267948966
duration: 10.0
