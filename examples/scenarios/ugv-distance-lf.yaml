name: ugv-distance-lf
description: 'Two unicycles: the follower keeps rho = 0.3 m and alpha = pi/6 to the
  leader (Sec. 3.3).'
agents:
- name: ugv_leader
  kind: unicycle
  role: leader
  position: [0.0, 0.0, 0.0]
  heading: 0.0
  velocity: [0.0, 0.0, 0.0]
  controller: {type: tracking}
- name: ugv_follower
  kind: unicycle
  role: follower
  position: [0.05, 0.05, 0.0]
  heading: 0.0
  velocity: [0.0, 0.0, 0.0]
  controller: {leader: ugv_leader, desired_distance: 0.3, desired_angle: 0.5235987755982988,
    gain: 1.0, type: distance}
reference:
  speed: 0.05
  turn_rates:
  - [0.0, 0.0]
  - [10.0, 0.02]
  - [20.0, 0.0]
  - [30.0, -0.02]
  - [40.0, 0.0]
  altitude: 2.0
  start: [0.0, 0.0, 0.0]
duration: 50.0
noise:
  velocity: {}
  bearing: 0.0
log_period: 0.01
simulator: {integration_scheme: runge_kutta3, max_step_size: 0.001, use_error_control: false}
