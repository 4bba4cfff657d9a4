# A formation nobody tuned for: N = 7, a leader *tree* (not a chain), other offsets, an
# S-shaped reference with a climb-free right-then-left turn, followers scattered at the start.
#
# Tree: V0 -> V1; V1 -> V2, V3; V2 -> V4, V6; V3 -> V5, V7. An arrowhead, 12 m spacing.
name: tree7
sample_time_s: 1.0
steps: 300
horizon: 3
seed: 7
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
  start: [5.0, -5.0, 20.0, 0.5]
  reference:
    - {until_step: 40, speed_mps: 0.8, yaw_rate_rps: 0.0}
    - {until_step: 140, speed_mps: 0.8, yaw_rate_rps: -0.012}
    - {until_step: 240, speed_mps: 0.8, yaw_rate_rps: 0.012}
    - {until_step: 300, speed_mps: 0.8, yaw_rate_rps: 0.0}
vehicles:
  - {id: 1, leader: 0, offset: [0, 0, 0, 0],      start: [0.0, 0.0, 15.0, 0.3]}
  - {id: 2, leader: 1, offset: [12, -12, 0, 0],   start: [-10.0, 14.0, 18.0, 0.2]}
  - {id: 3, leader: 1, offset: [12, 12, 0, 0],    start: [-8.0, -14.0, 24.0, 0.6]}
  - {id: 4, leader: 2, offset: [12, -12, 2, 0],   start: [-22.0, 28.0, 12.0, 0.0]}
  - {id: 5, leader: 3, offset: [12, 12, 2, 0],    start: [-20.0, -26.0, 26.0, 0.4]}
  - {id: 6, leader: 2, offset: [24, 0, 0, 0],     start: [-30.0, 8.0, 16.0, 0.1]}
  - {id: 7, leader: 3, offset: [24, 0, 0, 0],     start: [-28.0, -10.0, 22.0, 0.5]}
