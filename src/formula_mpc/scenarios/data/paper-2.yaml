# Paper IV-A, 2 followers: leader on the straight line y = 2.25 m from x = 1.2 m to 9.0 m,
# followers in a triangle behind it. Obstacles come from the seeded corridor-clutter layout;
# settings not written here are the defaults of formula_mpc.config.
name: paper-2
description: Leader and 2 followers in a triangle through seeded clutter.
workspace: {x_min: 0.0, x_max: 10.0, y_min: 0.0, y_max: 4.5}
robots:
  - {name: L, role: leader, start: [1.2, 2.25, 0.0], goal: [9.0, 2.25]}
  - {name: F1, role: follower, slot: [-0.5, 0.5], hears_leader: true, neighbors: [F2]}
  - {name: F2, role: follower, slot: [-0.5, -0.5], hears_leader: true, neighbors: [F1]}
obstacles: []
layout:
  kind: corridor-clutter
  corridor_half_width: 0.45
  edge_count: 6
  clutter_count: 6
