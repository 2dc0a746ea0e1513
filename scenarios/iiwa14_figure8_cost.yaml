# The figure-eight of scenarios/iiwa14_figure8.yaml tracked in the NMPC's cost, without
# inverse kinematics along it: W_p·‖p(q_k) − p*(t_k)‖² (W_p = 1e5 1/m²) plus the joint-space
# regulariser Q = 0.1 towards the start pose, which resolves the 7-DOF arm's redundancy.
# IPOPT with the exact Hessian (backend casadi): not real time (see the README).
# `drake-arm run --scenario scenarios/iiwa14_figure8_cost.yaml --out out/iiwa14_figure8_cost`
name: iiwa14_figure8_cost
model: package://drake_arm/iiwa14.urdf
controller:
  horizon: 10
  dt: 0.05
  Q: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
  R: 0.0001  # 1/(N·m)², every joint
  terminal_cost: stage
  backend: casadi
  prediction_method: implicit_midpoint
reference: !EndEffectorPath
  frame: iiwa_link_7
  offset: [0.0, 0.0, 0.1]
  shape: figure8
  center: [0.55, 0.0, 0.55]
  radius: 0.2
  normal: [1.0, 0.0, 0.0]
  period: 8.0
  initial_guess: [0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0]
  tracking: cost
  weight: 100000.0
duration: 16.0
