# The PID of the paper's Table 2 at dt = 0.01 s on the default reference, 10 s.
name: pid_dt0.01
controller: !PidSpec
  kp: [400.0, 400.0]
  ki: [100.0, 100.0]
  kd: [20.0, 20.0]
  dt: 0.01
  torque_limit: 20.0
duration: 10.0
