# Paper IV-A, 4 followers: a wedge behind the leader, whose straight path runs along
# y = 2.25 m from x = 1.5 m (the rear row then keeps 0.3 m to the wall) to 9.0 m.
# Denser clutter and a narrower free corridor than paper-2.
name: paper-4
description: Leader and 4 followers in a wedge through denser clutter.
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
