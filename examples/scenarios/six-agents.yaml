# One quadrotor leader, two quadrotor followers and three unicycle
# followers, one MPC each, in one diagram. The followers' desired bearings
# place the quadrotors behind and below the leader on either side (the
# thesis' bearing and its mirror) and the unicycles in a fan below it.
# The unicycles broadcast their positions, so that every follower's MPC
# keeps clear of them (without it two met for 4.8 s while they closed the
# fan); the quadrotors, pushed out of their overlapping start by the
# clearance rows, use the bearing guidance k = 1/s.
name: six-agents
description: A quadrotor leader with two quadrotor and three unicycle followers.
duration: 50.0
reference: {speed: 0.05, turn_rates: [[0.0, 0.0], [10.0, 0.02], [20.0, 0.0], [30.0, -0.02], [40.0, 0.0]], altitude: 2.0}
agents:
- {name: uav_leader, kind: quadrotor, role: leader, position: [0.0, 0.0, 1.0], velocity: [0.1, 0.0, 0.0]}
- name: uav_left
  kind: quadrotor
  role: follower
  position: [-0.15, 0.1, 1.04]
  controller: {type: mpc, leader: uav_leader, desired_bearing: [0.6, -0.6, 0.52915], bearing_velocity_gain: 1.0}
- name: uav_right
  kind: quadrotor
  role: follower
  position: [-0.15, -0.1, 1.04]
  controller: {type: mpc, leader: uav_leader, desired_bearing: [0.6, 0.6, 0.52915], bearing_velocity_gain: 1.0}
- name: ugv_left
  kind: unicycle
  broadcasts_position: true
  role: follower
  position: [-1.0, 1.0, 0.0]
  controller: {type: mpc, leader: uav_leader, desired_bearing: [0.6, -0.6, 0.52]}
- name: ugv_centre
  kind: unicycle
  broadcasts_position: true
  role: follower
  position: [-1.5, 0.0, 0.0]
  controller: {type: mpc, leader: uav_leader, desired_bearing: [0.85, 0.0, 0.52]}
- name: ugv_right
  kind: unicycle
  broadcasts_position: true
  role: follower
  position: [-1.0, -1.0, 0.0]
  controller: {type: mpc, leader: uav_leader, desired_bearing: [0.6, 0.6, 0.52]}
