# The paper's horizon study (Sect. 4.3.2; diagrams/horizon_study.py) as a sweep: the NMPC of
# the default scenario (Table 1: Q = diag(55, 55, 0.1, 0.1), R = diag(1e-3, 1e-3)) predicting
# with h = 0.1 s over N nodes, sampled at dt = 0.1 s and 0.01 s, 50 s per run (8 runs).
#   drake-arm sweep scenarios/sweeps/horizon_study.yaml --out out/horizon_sweep
# results.csv has the RMS error per joint and the solve times per (N, dt); the plots are the
# error per N and dt (heatmap), the error against N (lines) and the Pareto front of error
# against solve time, labelled with N.
base: ../default.yaml
set:
  duration: 50.0
  controller.prediction_step: 0.1
grid:
  controller.horizon: [3, 5, 8, 10]
  controller.dt: [0.1, 0.01]
