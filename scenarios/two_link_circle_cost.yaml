# The circle of scenarios/two_link_circle.yaml, tracked the other way: no inverse
# kinematics along the path. The NMPC's cost penalises the tip's distance to the circle,
# W_p·‖p(q_k) − p*(t_k)‖² with W_p = 1e5 1/m² at the prediction nodes (CasADi forward
# kinematics of the URDF's parse), and a small joint-space regulariser (Q) towards the start
# pose, the IK solution of the circle's first point; the arm starts there, moving along
# the circle (v₀ = J⁺ṗ*(0)). IPOPT with the exact Hessian (backend casadi).
# `drake-arm run --scenario scenarios/two_link_circle_cost.yaml --out out/two_link_circle_cost`
name: two_link_circle_cost
controller:
  horizon: 5
  dt: 0.1
  Q: [0.01, 0.01, 0.01, 0.01]
  R: [0.001, 0.001]
  terminal_cost: stage
reference: !EndEffectorPath
  frame: link2
  offset: [0.0, 0.0, 1.0]
  shape: circle
  center: [0.3, 0.0, 1.7]
  radius: 0.2
  normal: [0.0, 1.0, 0.0]
  period: 6.0
  tracking: cost
  weight: 100000.0
duration: 12.0
