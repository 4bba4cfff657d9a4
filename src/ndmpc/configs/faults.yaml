# The paper's case study (configs/paper.yaml) over a faulty network, the paper's future work:
# every inter-vehicle message is delayed by tau = 3 samples plus a jitter of 0..2 samples, and
# 20 % of the messages are lost, independently on every link (seeded: same seed, same losses).
#
# One change to the paper's controller: the horizon is p = 5, the network's worst nominal
# delay (tau + jitter). A broadcast plan then still reaches the present when it arrives; with
# p = 3 the leaders' plans are used up before they arrive, the chain's transients grow down to
# V5 and the one-step collision constraint (21) becomes infeasible (see docs/DESIGN.md).
#
# Displacements d~ are the leader's position seen from the follower, in the follower's frame
# (x forward, y left). The target V (apex V1, 10 m spacing), in V1's frame:
#   V2 (-10, +10), V3 (-10, -10), V4 (-20, +20), V5 (-20, -20), all at V1's height.
name: faults
sample_time_s: 1.0
steps: 350
horizon: 5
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
  tau: 3          # samples
  jitter: 2       # extra delay, uniform in 0..2 samples: messages overtake each other
  loss: 0.2       # Bernoulli loss of each message on each link
faults:           # the agents' policy by the age of their leader's data (defaults shown)
  fresh_age: 5    # = tau + jitter: older data is "predict" mode
  hold_age: 10    # fresh_age + p: older data means the leader is taken to have stopped
  reparent_age: 15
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
