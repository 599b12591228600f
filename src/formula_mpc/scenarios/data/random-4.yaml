# Paper IV-A's random worlds, 4 followers: the wedge of paper-4 among obstacles placed at
# random over the whole workspace, on the leader's path too. Each world is checked to have
# a passage for the compressed team (two robots abreast, half-width 0.30 m; see random-2).
name: random-4
description: Leader and 4 followers in a wedge among denser random obstacles.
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
  kind: random-clutter
  count: 17
  passage_half_width: 0.30
