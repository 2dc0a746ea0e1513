# Tune the paper's PID at dt = 0.1 s (saturation after the PID, no anti-windup, as the paper's;
# the default reference): Kp, Ki, Kd per joint, log-uniform, for the least RMS tracking error
# over 10 s (the arm falling costs 1000 or more, less the later it falls). Table 2's gains
# are 400/100/20 at dt = 0.01 s and 30/15/1.2 at dt = 0.1 s.
#   drake-arm tune scenarios/tunes/paper_pid_dt0.1.yaml --out out/tune_pid_dt0.1
base: ../pid_dt0.01.yaml
set:
  controller.dt: 0.1
  duration: 10.0
params:
  controller.kp.1: {loguniform: [1.0, 1.0e4]}
  controller.kp.2: {loguniform: [1.0, 1.0e4]}
  controller.ki.1: {loguniform: [0.1, 1.0e3]}
  controller.ki.2: {loguniform: [0.1, 1.0e3]}
  controller.kd.1: {loguniform: [0.1, 300.0]}
  controller.kd.2: {loguniform: [0.1, 300.0]}
objective:
  error: rms
  fall: 1000.0
trials: 40
sampler: tpe
seed: 0
