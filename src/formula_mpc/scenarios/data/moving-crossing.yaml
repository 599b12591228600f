# Moving obstacles: the paper-2 team (leader and 2 followers in a triangle) drives along
# y = 2.25 m from x = 1.2 m to 9.0 m while four obstacles cross its path at 0.3 m/s, at the
# team's cruise speed: two at constant velocity (bouncing off the walls) and two on seeded
# random walks that start heading across the path. --seed N changes the walks and perturbs
# starts and goals by up to 5 cm / 3 degrees (docs/faults.md, "Moving obstacles").
name: moving-crossing
description: "Leader and 2 followers cross the paths of four obstacles moving at 0.3 m/s."
workspace: {x_min: 0.0, x_max: 10.0, y_min: 0.0, y_max: 4.5}
duration: 60.0
robots:
  - {name: L, role: leader, start: [1.2, 2.25, 0.0], goal: [9.0, 2.25]}
  - {name: F1, role: follower, slot: [-0.5, 0.5], hears_leader: true, neighbors: [F2]}
  - {name: F2, role: follower, slot: [-0.5, -0.5], hears_leader: true, neighbors: [F1]}
obstacles:
  - {x: 3.5, y: 0.6, r: 0.25, motion: {kind: constant-velocity, velocity: [0.0, 0.3]}}
  - {x: 6.0, y: 3.9, r: 0.25, motion: {kind: constant-velocity, velocity: [0.0, -0.3]}}
  - {x: 4.8, y: 3.9, r: 0.2, motion: {kind: random-walk, speed: 0.3, turn_rate_std: 0.3, heading: -1.5707963267948966}}
  - {x: 7.5, y: 0.6, r: 0.2, motion: {kind: random-walk, speed: 0.3, turn_rate_std: 0.3, heading: 1.5707963267948966}}
perturbation: {kind: start-goal, position: 0.05, heading: 0.05235987755982988}
