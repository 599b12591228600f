# Paper IV-A's random worlds, 8 followers: the 3x3 grid of paper-8 among obstacles placed
# at random over the whole workspace, on the leader's path too. Each world is checked to
# have a passage for the compressed team, whose grid folds into two columns (two robots
# abreast, half-width 0.30 m; see random-2).
name: random-8
description: Leader and 8 followers in a 3x3 grid among the densest random obstacles.
workspace: {x_min: 0.0, x_max: 10.0, y_min: 0.0, y_max: 4.5}
duration: 50.0
robots:
  - {name: L, role: leader, start: [1.5, 2.25, 0.0], goal: [9.0, 2.25]}
  - {name: F1, role: follower, slot: [0.0, 0.5], hears_leader: true, neighbors: [F4]}
  - {name: F2, role: follower, slot: [0.0, -0.5], hears_leader: true, neighbors: [F5]}
  - {name: F3, role: follower, slot: [-0.5, 0.0], hears_leader: true, neighbors: [F4, F5, F6]}
  - {name: F4, role: follower, slot: [-0.5, 0.5], neighbors: [F1, F3, F7]}
  - {name: F5, role: follower, slot: [-0.5, -0.5], neighbors: [F2, F3, F8]}
  - {name: F6, role: follower, slot: [-1.0, 0.0], neighbors: [F3, F7, F8]}
  - {name: F7, role: follower, slot: [-1.0, 0.5], neighbors: [F4, F6]}
  - {name: F8, role: follower, slot: [-1.0, -0.5], neighbors: [F5, F6]}
obstacles: []
layout:
  kind: random-clutter
  count: 22
  passage_half_width: 0.30
