# The paper's case study (section 4; SPEC section 5): five quadrotors in a V, a chain of leaders
# V0 -> V1 -> V2 -> V3 -> V4 -> V5, 350 samples of Ts = 1 s on a curvilinear reference.
#
# Displacements d~ are the leader's position seen from the follower, in the follower's frame
# (x forward, y left). The target V (apex V1, 10 m spacing), in V1's frame:
#   V2 (-10, +10), V3 (-10, -10), V4 (-20, +20), V5 (-20, -20), all at V1's height.
name: paper
sample_time_s: 1.0
steps: 350
horizon: 3
seed: 0
limits:
  v_max: [2.5, 2.5, 2.5, 0.075]     # m/s, m/s, m/s, rad/s
  a_max: [0.25, 0.25, 0.25, 0.005]  # m/s^2, m/s^2, m/s^2, rad/s^2
weights:
  rho: [10, 10, 10, 200]
  nu: 0.5
  mu: 0.5
  sigma: 1.0
  lambda: 0.4
safety:
  d_safe_m: 0.75         # collision distance of (21)
  d_contraction_m: 0.5   # slack of the contraction constraint (25d)
  s_max: 0.99
network:
  tau: 1
options:
  formulation: paper     # the paper's (25) (SPEC 3); every other scenario flies the robust one (SPEC 7)
  effort_reference: own  # the paper's mu |u|^2; "leader" removes the lag while moving
  collision: one_step    # the paper's (21); "horizon" uses the others' published plans
solver:
  method: sqp
  max_iter: 50
  jit: true
leader:
  start: [0.0, 0.0, 10.0, 0.0]
  # V0 cruises, turns left by 0.01 rad/s for 200 s (115 degrees), then cruises again.
  reference:
    - {until_step: 60, speed_mps: 1.0, yaw_rate_rps: 0.0}
    - {until_step: 260, speed_mps: 1.0, yaw_rate_rps: 0.01}
    - {until_step: 400, speed_mps: 1.0, yaw_rate_rps: 0.0}
vehicles:
  - {id: 1, leader: 0, offset: [0, 0, 0, 0],     start: [-3.0, 2.0, 8.0, 0.1]}
  - {id: 2, leader: 1, offset: [10, -10, 0, 0],  start: [-14.0, 13.0, 4.0, -0.15]}
  - {id: 3, leader: 2, offset: [0, 20, 0, 0],    start: [-12.0, -9.0, 14.0, 0.2]}
  - {id: 4, leader: 3, offset: [10, -30, 0, 0],  start: [-27.0, 24.0, 6.0, 0.1]}
  - {id: 5, leader: 4, offset: [0, 40, 0, 0],    start: [-24.0, -22.0, 12.0, -0.1]}
