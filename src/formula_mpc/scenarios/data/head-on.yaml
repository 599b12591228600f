# Two robots swap places on one line: each starts at the other's goal, facing it. Exactly
# symmetric (the barrier gradient is parallel to both headings, so the safety filter can
# only brake): without deadlock resolution both stop face to face. Each robot is a leader of
# itself; seeded perturbed variants move starts and goals slightly (docs/deadlock.md).
# Each robot's unobstructed trip (4 m at the 0.3 m/s cruise speed) takes 13.3 s; the time
# limit, the default 40 s, is three times that, as for every deadlock scenario
# (docs/deadlock.md).
name: head-on
description: "Two robots swap places on one line, face to face: the two-robot deadlock."
workspace: {x_min: -3.0, x_max: 3.0, y_min: -1.5, y_max: 1.5}
robots:
  - {name: W, role: leader, start: [-2.0, 0.0, 0.0], goal: [2.0, 0.0]}
  - {name: E, role: leader, start: [2.0, 0.0, 3.141592653589793], goal: [-2.0, 0.0]}
obstacles: []
perturbation: {kind: start-goal, position: 0.05, heading: 0.05235987755982988}
