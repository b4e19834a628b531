name: uav-tracking
description: A quadrotor tracks the reference at z = 2 m with the cascaded PID of
  Eq. 2.27-2.29 (Sec. 2.1.6).
agents:
- name: uav
  kind: quadrotor
  role: tracker
  position: [0.0, 0.0, 1.0]
  heading: 0.0
  velocity: [0.0, 0.0, 0.0]
  controller: {type: tracking}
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
