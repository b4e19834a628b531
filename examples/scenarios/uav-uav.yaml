name: uav-uav
description: Quadrotor follower with a bearing MPC behind the quadrotor leader (Sec.
  5.1).
agents:
- name: uav_leader
  kind: quadrotor
  role: leader
  position: [0.0, 0.0, 1.0]
  heading: 0.0
  velocity: [0.1, 0.0, 0.0]
  controller: {type: tracking}
- name: uav_follower
  kind: quadrotor
  role: follower
  position: [-0.15, 0.0, 1.04]
  heading: 0.0
  velocity: [0.1, 0.0, -0.46]
  controller:
    leader: uav_leader
    desired_bearing: [0.6, 0.6, 0.52915]
    horizon: 80
    period: 0.001
    solver: auto
    distance: 'true'
    jacobian_interval: 10
    bearing_velocity_gain: 1.0
    weights: {}
    type: mpc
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
