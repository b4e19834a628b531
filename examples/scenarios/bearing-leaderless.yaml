type: formation
name: bearing-leaderless
description: Four single integrators reach a square from bearings only, no leader
  (Eq. 4.5); centroid and scale invariant.
target:
- [0.0, 0.0]
- [2.0, 0.0]
- [2.0, 2.0]
- [0.0, 2.0]
edges:
- [0, 1]
- [1, 2]
- [2, 3]
- [3, 0]
- [0, 2]
initial:
- [0.3, -0.4]
- [1.6, 0.5]
- [2.4, 1.2]
- [-0.5, 1.5]
law: leaderless
leaders: []
leader_velocity: []
target_headings: []
initial_headings: []
gain: 1.0
integral_gain: 0.5
duration: 30.0
log_period: 0.01
