# Tune the paper's NMPC at dt = 0.1 s (Table 1's N = 5, h = 0.1 s; the default reference):
# Q and R per entry, log-uniform, for the least RMS tracking error over 10 s (the arm falling
# costs 1000 or more). Table 2's weights are Q = diag(500, 55, 0.1, 0.1), R = diag(1e-3, 1e-4).
#   drake-arm tune scenarios/tunes/paper_nmpc_dt0.1.yaml --out out/tune_nmpc_dt0.1
# then run the best for the paper's 50 s:
#   drake-arm run --scenario out/tune_nmpc_dt0.1/best.yaml --duration 50 --out out/tuned_nmpc_dt0.1
base: ../nmpc_dt0.01.yaml
set:
  controller.dt: 0.1
  duration: 10.0
params:
  controller.Q.1: {loguniform: [1.0, 1.0e5]}
  controller.Q.2: {loguniform: [1.0, 1.0e5]}
  controller.Q.3: {loguniform: [1.0e-3, 100.0]}
  controller.Q.4: {loguniform: [1.0e-3, 100.0]}
  controller.R.1: {loguniform: [1.0e-6, 1.0e-1]}
  controller.R.2: {loguniform: [1.0e-6, 1.0e-1]}
objective:
  error: rms
  fall: 1000.0
trials: 40
sampler: tpe
seed: 0
