# paper-4 with the fault targets of docs/faults.md: every robot perceives positions with
# 2 cm Gaussian noise per axis, and every broadcast state and plan is lost with
# probability 0.2 or arrives 100 ms (2 steps) late. The filter's margin is the robust
# margin for that noise, robust_margin(faults) = 0.02 + 3 sqrt(2) 0.02 m, rounded up.
name: paper-4-faults
description: paper-4 with 2 cm sensing noise, 20 % message drop and 100 ms delay.
workspace: {x_min: 0.0, x_max: 10.0, y_min: 0.0, y_max: 4.5}
duration: 45.0
robots:
  - {name: L, role: leader, start: [1.5, 2.25, 0.0], goal: [9.0, 2.25]}
  - {name: F1, role: follower, slot: [-0.5, 0.45], hears_leader: true, neighbors: [F3]}
  - {name: F2, role: follower, slot: [-0.5, -0.45], hears_leader: true, neighbors: [F4]}
  - {name: F3, role: follower, slot: [-1.0, 0.9], neighbors: [F1]}
  - {name: F4, role: follower, slot: [-1.0, -0.9], neighbors: [F2]}
obstacles: []
layout:
  kind: corridor-clutter
  corridor_half_width: 0.40
  edge_count: 7
  clutter_count: 10
faults:
  sensing: {position_std: 0.02}
  comms: {drop: 0.2, delay_s: 0.1}
controller:
  name: formula
  params:
    safety: {margin: 0.105}
