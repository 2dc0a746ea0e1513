# The NMPC sampled at dt = 0.01 s, predicting with Table 1's T = 0.1 s (N = 5), 10 s.
name: nmpc_dt0.01
controller: !NmpcSpec
  dt: 0.01
  prediction_step: 0.1
duration: 10.0
