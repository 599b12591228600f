# Paper IV-A, 8 followers: a 3x3 grid with the leader front-centre, 0.5 m spacing; the
# leader's straight path runs along y = 2.25 m from x = 1.5 m (the rear row keeps 0.3 m to
# the wall) to 9.0 m. Each follower hears its grid neighbours; the robots beside and behind
# the leader hear it. The densest clutter and the narrowest free corridor.
name: paper-8
description: Leader and 8 followers in a 3x3 grid through the densest clutter.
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
  kind: corridor-clutter
  corridor_half_width: 0.35
  edge_count: 8
  clutter_count: 14
