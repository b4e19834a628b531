type: formation
name: bearing-quadrotors
description: Four quadrotors on the simplified model 4.6 reach a tetrahedron from
  bearings in their own yaw frames (Eq. 4.13-4.14).
target:
- [0.0, 0.0, 0.0]
- [2.0, 0.0, 0.0]
- [1.0, 1.8, 0.0]
- [1.0, 0.6, 1.6]
edges:
- [0, 1]
- [0, 2]
- [0, 3]
- [1, 0]
- [1, 2]
- [1, 3]
- [2, 0]
- [2, 1]
- [2, 3]
- [3, 0]
- [3, 1]
- [3, 2]
initial:
- [0.3, -0.3, 0.2]
- [2.2, 0.4, -0.2]
- [0.6, 2.1, 0.3]
- [1.3, 0.9, 1.2]
law: yaw
leaders: []
leader_velocity: []
target_headings: [0.0, 0.0, 0.0, 0.0]
initial_headings: [0.2, -0.3, 0.4, 0.1]
gain: 1.0
integral_gain: 0.5
duration: 30.0
log_period: 0.01
