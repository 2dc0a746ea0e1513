# The KUKA LBR iiwa 14 (7 DOF; drake_arm/models/iiwa14.urdf, Drake's inertias, damping
# 0.5 N·m·s/rad per joint; q = 0 stands straight up) tracking one sinusoid per joint
# about a bent pose with the NMPC (N = 10, h = dt = 0.05 s, fast SQP backend).
# The light last link makes the damping stiff (decay rate 520/s: RK4 would need 27
# substeps at h = 0.05 s), so the prediction is the A-stable implicit midpoint rule.
# `drake-arm run --scenario scenarios/iiwa14.yaml --out out/iiwa14`
name: iiwa14_nmpc
model: package://drake_arm/iiwa14.urdf
controller:
  horizon: 10
  dt: 0.05
  Q: [100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
  R: 0.0001  # 1/(N·m)², every joint
  backend: fast
  prediction_method: implicit_midpoint
reference:
  offset: [0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0]
  amplitude: [0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.6]
  frequency: [0.5, 0.7, 0.6, 0.8, 0.9, 1.0, 1.1]
  phase: 1.5707963267948966
duration: 10.0
