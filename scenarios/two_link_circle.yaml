# The paper's arm draws a circle with its tip (the point mass M2, 1 m along link2):
# centre (0.3, 0, 1.7) m, radius 0.2 m, in the arm's x-z plane (normal +y), one lap in 6 s,
# two laps. The NMPC (Table 1's settings, as scenarios/default.yaml) tracks joint references
# from Drake's InverseKinematics along the circle (drake_arm/end_effector.py): a periodic
# cubic spline through IK samples every 0.02 s, with its velocities and accelerations as
# the feed-forward. The arm starts on the reference (at q_ref(0) with v_ref(0)).
# `drake-arm run --scenario scenarios/two_link_circle.yaml --out out/two_link_circle`
name: two_link_circle_ik
reference: !EndEffectorPath
  frame: link2
  offset: [0.0, 0.0, 1.0]
  shape: circle
  center: [0.3, 0.0, 1.7]
  radius: 0.2
  normal: [0.0, 1.0, 0.0]
  period: 6.0
duration: 12.0
