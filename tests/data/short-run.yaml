# paper-2, layout seed 0, cut to 5 s (tests/test_certificate.py).
name: short-run
description: 'paper-2 at layout seed 0, 5 s: a quick FORMULA run for the CLI tests.'
workspace:
  x_min: 0.0
  x_max: 10.0
  y_min: 0.0
  y_max: 4.5
  walls: true
dt: 0.05
duration: 5.0
goal_tolerance: 0.15
safety_distance: 0.05
sensing_radius: 1.5
robot:
  radius: 0.1
  v_min: 0.0
  v_max: 0.5
  a_min: -1.0
  a_max: 1.0
  omega_min: -2.0
  omega_max: 2.0
robots:
- name: L
  role: leader
  start:
  - 1.2
  - 2.25
  - 0.0
  - 0.0
  goal:
  - 9.0
  - 2.25
  hears_leader: false
  neighbors: []
- name: F1
  role: follower
  start:
  - 0.7
  - 2.75
  - 0.0
  - 0.0
  slot:
  - -0.5
  - 0.5
  hears_leader: true
  neighbors:
  - F2
- name: F2
  role: follower
  start:
  - 0.7
  - 1.75
  - 0.0
  - 0.0
  slot:
  - -0.5
  - -0.5
  hears_leader: true
  neighbors:
  - F1
obstacles:
- x: 1.916
  y: 1.58
  r: 0.204
- x: 3.48
  y: 3.378
  r: 0.313
- x: 4.786
  y: 1.287
  r: 0.296
- x: 5.693
  y: 3.014
  r: 0.313
- x: 6.006
  y: 1.351
  r: 0.157
- x: 7.111
  y: 3.239
  r: 0.323
- x: 9.399
  y: 3.859
  r: 0.227
- x: 1.773
  y: 2.991
  r: 0.228
- x: 7.488
  y: 1.425
  r: 0.317
- x: 4.556
  y: 3.269
  r: 0.18
- x: 3.837
  y: 1.018
  r: 0.338
- x: 8.803
  y: 0.723
  r: 0.239
seed: 0
