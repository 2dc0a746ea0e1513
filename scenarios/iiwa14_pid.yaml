# The PID on the iiwa's task of iiwa14.yaml, sampled at 2 ms.
name: iiwa14_pid
model: package://drake_arm/iiwa14.urdf
controller: !PidSpec
  kp: [800.0, 800.0, 400.0, 400.0, 100.0, 100.0, 10.0]
  ki: [50.0, 50.0, 25.0, 25.0, 5.0, 5.0, 1.0]
  kd: [60.0, 60.0, 30.0, 30.0, 3.0, 3.0, 0.1]
  dt: 0.002
reference:
  offset: [0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0]
  amplitude: [0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.6]
  frequency: [0.5, 0.7, 0.6, 0.8, 0.9, 1.0, 1.1]
  phase: 1.5707963267948966
duration: 10.0
