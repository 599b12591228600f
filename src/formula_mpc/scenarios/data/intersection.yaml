# Paper IV-A, intersection: four robots on the compass points, 2 m from the origin, each
# heading for the opposite point, so all four straight paths cross at the origin. Fully
# symmetric, no obstacles: the worst case for deadlock. Each robot is a leader of itself.
# --seed N > 0 perturbs starts and goals by up to 5 cm / 3 degrees; seed 0 is exactly symmetric.
# Each robot's unobstructed trip (4 m at the 0.3 m/s cruise speed) takes 13.3 s; the time
# limit, the default 40 s, is three times that, as for every deadlock scenario
# (docs/deadlock.md).
name: intersection
description: "Four robots swap sides through the origin: the symmetric deadlock case."
workspace: {x_min: -3.0, x_max: 3.0, y_min: -3.0, y_max: 3.0}
robots:
  - {name: W, role: leader, start: [-2.0, 0.0, 0.0], goal: [2.0, 0.0]}
  - {name: E, role: leader, start: [2.0, 0.0, 3.141592653589793], goal: [-2.0, 0.0]}
  - {name: S, role: leader, start: [0.0, -2.0, 1.5707963267948966], goal: [0.0, 2.0]}
  - {name: N, role: leader, start: [0.0, 2.0, -1.5707963267948966], goal: [0.0, -2.0]}
obstacles: []
perturbation: {kind: start-goal, position: 0.05, heading: 0.05235987755982988}
