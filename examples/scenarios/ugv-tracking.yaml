name: ugv-tracking
description: A unicycle tracks the reference with the law of Eq. 2.16-2.20 (Sec.
  2.1.4).
agents:
- name: ugv
  kind: unicycle
  role: tracker
  position: [0.1, 0.1, 0.0]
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
