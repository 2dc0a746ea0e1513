# The fault study's Monte-Carlo version (drake_arm/studies/fault_study.py), NMPC: the paper's
# NMPC at dt = 0.01 s (Table 2: Q = diag(500, 55, 0.1, 0.1), R = diag(1e-3, 1e-4), h = 0.1 s)
# on a plant whose end mass M2 is uniform in ±50 % of the controller's 1 kg (20 draws), with
# the study's measurement noise (0.005 rad, 0.05 rad/s) under 10 noise seeds each: 200 runs
# of 10 s. fault_mc_pid.yaml is the same study for the PID.
#   drake-arm sweep scenarios/sweeps/fault_mc_nmpc.yaml --out out/fault_mc_nmpc
base: ../nmpc_dt0.01.yaml
set:
  controller.Q: [500.0, 55.0, 0.1, 0.1]
  controller.R: [0.001, 0.0001]
  faults.noise_std: [0.005, 0.005, 0.05, 0.05]
random:
  samples: 20
  seed: 0
  axes:
    faults.plant_arm.M2: {uniform: [0.5, 1.5]}
seeds: 10
