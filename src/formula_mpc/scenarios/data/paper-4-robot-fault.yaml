# paper-4 in which follower F1 (front left, heard by F3) stops at t = 5 s, in the middle
# of the clutter: the others avoid it as an obstacle and F3 re-attaches to the leader.
name: paper-4-robot-fault
description: paper-4 with follower F1 stopping at 5 s; F3 re-attaches to the leader.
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
  failures:
    - {robot: F1, at_s: 5.0, mode: stop}
