name: team-faults
description: 'The team with faults: bearing dropouts, outliers, message loss and
  delay, forced solver failures, a worn rotor and a lower wheel limit.'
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
- name: ugv_1
  kind: unicycle
  role: follower
  position: [-0.3, 0.0, 0.0]
  heading: 0.0
  velocity: [0.0, 0.0, 0.0]
  controller:
    leader: uav_leader
    desired_bearing: [0.6029009032936056, 0.6029009032936056, 0.5225141161877915]
    horizon: 80
    period: 0.001
    solver: auto
    distance: 'true'
    jacobian_interval: 10
    weights: {}
    type: mpc
- name: ugv_2
  kind: unicycle
  role: follower
  position: [0.3, 0.0, 0.0]
  heading: 0.0
  velocity: [0.0, 0.0, 0.0]
  controller:
    leader: uav_leader
    desired_bearing: [0.6029009032936056, -0.6029009032936056, 0.5225141161877915]
    horizon: 80
    period: 0.001
    solver: auto
    distance: 'true'
    jacobian_interval: 10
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
faults:
- {type: bearing_dropout, agent: uav_follower, start: 25.0, duration: 1.0}
- {type: solver_failure, agent: uav_follower, probability: 0.02}
- {type: rotor_efficiency, agent: uav_follower, start: 30.0, rotor: 0, factor: 0.9}
- {type: bearing_outliers, agent: ugv_1, probability: 0.01, magnitude: 0.5}
- type: message_loss
  agent: ugv_1
  probability: 0.1
  bursts:
  - {start: 35.0, duration: 0.5}
- {type: message_delay, agent: ugv_2, seconds: 0.05}
- {type: wheel_limit, agent: ugv_2, start: 20.0, limit: 10.0}
- {type: bearing_dropout, agent: ugv_2, start: 40.0, duration: 1.0}
