# The 3-DOF spatial arm (drake_arm/models/three_link_arm.urdf: base yaw, shoulder and
# elbow pitch; q = 0 stands straight up) tracking one sinusoid per joint about a bent
# pose, with the NMPC (N = 10, h = dt = 0.05 s). Limits are the URDF's (±170°/±110°/±150°,
# 3.0/2.5/3.5 rad/s, 15/30/10 N·m); the joints' damping is small enough for RK4 at h.
# `drake-arm run --scenario scenarios/three_link_arm.yaml --out out/three_link_arm`
name: three_link_nmpc
model: package://drake_arm/three_link_arm.urdf
controller:
  horizon: 10
  dt: 0.05
  Q: [100.0, 100.0, 100.0, 1.0, 1.0, 1.0]  # angles (1/rad²), then velocities (s²/rad²)
  R: 0.001  # 1/(N·m)², every joint
reference:
  offset: [0.0, 0.4, 0.6]
  amplitude: [0.6, 0.3, 0.4]
  frequency: [0.5, 0.7, 0.9]
  phase: 1.5707963267948966  # cosines: the reference starts at rest, as the arm does
duration: 10.0
