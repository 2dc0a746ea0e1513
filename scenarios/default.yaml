# The default scenario: the URDF arm (MultibodyPlant) tracks two sinusoids of
# different frequencies about the upright pose (θ = 0 is upright),
#   θ_ref,1 = 0.4·cos(0.8·t) rad,  θ_ref,2 = 0.3·cos(1.3·t) rad
# (a_i + A_i·sin(ω_i·t + φ_i) with φ_i = π/2: the reference starts at rest),
# starting at rest on the reference (initial_state left out: at rest at
# q_ref(0)), with the NMPC of the paper's Table 1 (N = 5, h = dt = 0.1 s), 10 s.
# Load it with drake_arm.scenario.load_scenario; keys left out keep their
# defaults (see drake_arm/scenario.py). A `controller: !PidSpec {...}` picks
# the PID instead.
name: default
arm: {M1: 1.0, M2: 1.0, L1: 1.0, L2: 1.0, g: 9.81}
plant: multibody
controller:
  horizon: 5
  dt: 0.1
  Q: [55.0, 55.0, 0.1, 0.1]
  R: [0.001, 0.001]
  terminal_cost: lqr
  torque_reference: feedforward
  angle_limit: 3.141592653589793
  velocity_limit: 10.0
  torque_limit: 20.0
  coriolis: lagrange
  backend: casadi
reference:
  offset: [0.0, 0.0]
  amplitude: [0.4, 0.3]
  frequency: [0.8, 1.3]
  phase: [1.5707963267948966, 1.5707963267948966]
duration: 10.0
seed: 0
