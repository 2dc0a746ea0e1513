name: default
arm:
  M1: 1.0
  M2: 1.0
  L1: 1.0
  L2: 1.0
  g: 9.81
payloads: []
plant: multibody
controller: !PidSpec
  kp: [400.0, 400.0]
  ki: [100.0, 100.0]
  kd: [20.0, 20.0]
  dt: 0.01
  anti_windup: none
reference:
  offset: [0.0, 0.0]
  amplitude: [0.4, 0.3]
  frequency: [0.8, 1.3]
  phase: [1.5707963267948966, 1.5707963267948966]
duration: 0.2
seed: 0
abort_angle: 6.283185307179586
simulator:
  integration_scheme: runge_kutta3
  max_step_size: 0.01
  accuracy: 1.0e-06
faults:
  plant_payloads: []
  torque_pulses: []
  noise_std: [0.0]
  sensor_dropouts: []
