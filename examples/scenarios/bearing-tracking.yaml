type: formation
name: bearing-tracking
description: Two leaders, stationary for 10 s then at constant velocity; three followers
  track p_f*(t) with the PI law (Eq. 4.26).
target:
- [0.0, 0.0]
- [2.0, 0.0]
- [2.0, 2.0]
- [0.0, 2.0]
- [1.0, 3.0]
edges:
- [2, 1]
- [2, 3]
- [3, 0]
- [3, 2]
- [2, 0]
- [4, 2]
- [4, 3]
initial:
- [0.0, 0.0]
- [2.0, 0.0]
- [2.6, 1.2]
- [-0.4, 2.5]
- [1.5, 2.4]
law: proportional-integral
leaders: [0, 1]
leader_velocity:
- - 0.0
  - [0.0, 0.0]
- - 10.0
  - [0.1, 0.05]
target_headings: []
initial_headings: []
gain: 3.0
integral_gain: 3.0
duration: 40.0
log_period: 0.01
