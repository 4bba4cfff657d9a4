# Two vehicles: V1 follows V0, V2 follows V1 (a leader and a follower agent, for quick tests).
name: pair
sample_time_s: 1.0
steps: 80
horizon: 3
seed: 2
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
    - {until_step: 80, speed_mps: 1.0, yaw_rate_rps: 0.01}
vehicles:
  - {id: 1, leader: 0, offset: [0, 0, 0, 0],   start: [-2.0, 1.0, 9.0, 0.0]}
  - {id: 2, leader: 1, offset: [10, 0, 0, 0],  start: [-14.0, 3.0, 6.0, 0.1]}
