# A unicycle leads a quadrotor (which sees it below, ahead) and a second
# unicycle. A ground leader reports no attitude or thrust: the quadrotor's
# MPC takes it for a level leader at hover thrust.
name: ugv-leads-uav
description: A unicycle leader with a quadrotor and a unicycle follower.
duration: 50.0
reference: {speed: 0.05, turn_rates: [[0.0, 0.0], [10.0, 0.02], [20.0, 0.0], [30.0, -0.02], [40.0, 0.0]]}
agents:
- {name: ugv_leader, kind: unicycle, role: leader, position: [0.0, 0.0, 0.0]}
- name: uav_follower
  kind: quadrotor
  role: follower
  position: [-0.8, 0.0, 1.0]
  controller: {type: mpc, leader: ugv_leader, desired_bearing: [0.6, 0.0, -0.8]}
- name: ugv_follower
  kind: unicycle
  role: follower
  position: [-0.3, -0.3, 0.0]
  controller: {type: mpc, leader: ugv_leader, desired_bearing: [0.8, 0.6, 0.0]}
