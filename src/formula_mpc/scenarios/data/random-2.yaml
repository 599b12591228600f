# Paper IV-A's random worlds, 2 followers: the team of paper-2 among obstacles placed at
# random over the whole workspace, on the leader's path too. Each world is checked to have
# a passage for the compressed team: two robots abreast (2 x 0.2 m + 0.05 m) with the
# safety distance on both sides, half-width 0.30 m. Seeds are disjoint from the learned
# barrier's training layouts (a different generator and seed stream).
name: random-2
description: Leader and 2 followers in a triangle among random obstacles, on its path too.
workspace: {x_min: 0.0, x_max: 10.0, y_min: 0.0, y_max: 4.5}
robots:
  - {name: L, role: leader, start: [1.2, 2.25, 0.0], goal: [9.0, 2.25]}
  - {name: F1, role: follower, slot: [-0.5, 0.5], hears_leader: true, neighbors: [F2]}
  - {name: F2, role: follower, slot: [-0.5, -0.5], hears_leader: true, neighbors: [F1]}
obstacles: []
layout:
  kind: random-clutter
  count: 12
  passage_half_width: 0.30
