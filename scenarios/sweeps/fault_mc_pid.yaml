# The fault study's Monte-Carlo version (drake_arm/studies/fault_study.py), PID: the paper's
# PID at dt = 0.01 s (Table 2: Kp, Ki, Kd = 400, 100, 20) on a plant whose end mass M2 is
# uniform in ±50 % of 1 kg (the same 20 draws as fault_mc_nmpc.yaml: the same seed), with
# the study's measurement noise under 10 noise seeds each: 200 runs of 10 s.
#   drake-arm sweep scenarios/sweeps/fault_mc_pid.yaml --out out/fault_mc_pid
base: ../pid_dt0.01.yaml
set:
  faults.noise_std: [0.005, 0.005, 0.05, 0.05]
random:
  samples: 20
  seed: 0
  axes:
    faults.plant_arm.M2: {uniform: [0.5, 1.5]}
seeds: 10
