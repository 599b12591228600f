# A triangle formation (leader + 2 followers, slots (-0.5, +-0.5) m) must pass a wall that
# spans the workspace at x = 4 m: overlapping circles of radius 0.3 m (inside the neural
# barrier's training range) every 0.4 m, with one gap on the leader's path of 0.5 m between
# obstacle surfaces. That is only slightly wider than two robots (0.4 m): one robot needs
# 2 (R + s + margin) = 0.34 m, two abreast 0.61 m, so the followers must compress and pass
# one after the other. The wall ends 0.2 m beyond the workspace's long walls, so going
# round it means leaving the workspace (counted in workspace_exits, and not a success).
# The leader's unobstructed trip takes 20 s; the time limit is three times that, because the
# follower that yields at the doorway has to back off along the wall and come back.
name: narrow-passage
description: "Leader and 2 followers pass a wall through one gap 0.5 m wide."
workspace: {x_min: 0.0, x_max: 8.0, y_min: 0.0, y_max: 4.5}
duration: 60.0
robots:
  - {name: L, role: leader, start: [1.0, 2.25, 0.0], goal: [7.0, 2.25]}
  - {name: F1, role: follower, slot: [-0.5, 0.5], hears_leader: true, neighbors: [F2]}
  - {name: F2, role: follower, slot: [-0.5, -0.5], hears_leader: true, neighbors: [F1]}
obstacles:
  - {x: 4.0, y: 0.1, r: 0.3}
  - {x: 4.0, y: 0.5, r: 0.3}
  - {x: 4.0, y: 0.9, r: 0.3}
  - {x: 4.0, y: 1.3, r: 0.3}
  - {x: 4.0, y: 1.7, r: 0.3}
  - {x: 4.0, y: 2.8, r: 0.3}
  - {x: 4.0, y: 3.2, r: 0.3}
  - {x: 4.0, y: 3.6, r: 0.3}
  - {x: 4.0, y: 4.0, r: 0.3}
  - {x: 4.0, y: 4.4, r: 0.3}
perturbation: {kind: start-goal, position: 0.05, heading: 0.05235987755982988}
