# The smallest flight: one vehicle V1 follows the virtual leader V0 (2 processes + supervisor).
# Used by the CI's 2-process tests and as a quick demo.
name: solo
sample_time_s: 1.0
steps: 60
horizon: 3
seed: 1
limits:
  v_max: [2.5, 2.5, 2.5, 0.075]
  a_max: [0.25, 0.25, 0.25, 0.005]
weights:
  rho: [10, 10, 10, 200]
  nu: 0.5
  mu: 0.5
  sigma: 1.0
  lambda: 0.4
safety:
  d_safe_m: 0.75
  d_contraction_m: 0.5
leader:
  start: [0.0, 0.0, 10.0, 0.0]
  reference:
    - {until_step: 20, speed_mps: 1.0, yaw_rate_rps: 0.0}
    - {until_step: 60, speed_mps: 1.0, yaw_rate_rps: 0.02}
vehicles:
  - {id: 1, leader: 0, offset: [0, 0, 0, 0], start: [-4.0, 3.0, 7.0, 0.2]}
