# The KUKA LBR iiwa 14 (7 DOF) draws a figure-eight (Gerono's lemniscate, 0.4 m wide and
# 0.2 m high) in the vertical plane x = 0.55 m with a point 0.1 m beyond its flange
# (iiwa_link_7), one lap in 8 s. Joint references from Drake's InverseKinematics along the
# path; the redundancy is resolved by the solution nearest the first sample's, which
# starts from initial_guess (a bent pose). The NMPC is scenarios/iiwa14.yaml's.
# `drake-arm run --scenario scenarios/iiwa14_figure8.yaml --out out/iiwa14_figure8`
name: iiwa14_figure8_ik
model: package://drake_arm/iiwa14.urdf
controller:
  horizon: 10
  dt: 0.05
  Q: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
  R: 0.0001  # 1/(N·m)², every joint
  backend: fast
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
duration: 16.0
