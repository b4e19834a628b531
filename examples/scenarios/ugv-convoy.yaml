# A unicycle leader and two unicycle followers keeping it ahead-left and
# ahead-right, each with its own bearing MPC (directed edges). They start
# 0.72 m from the leader, clear of the 0.1 m its clearance rows keep (from
# 0.36 m the rows first pushed them away: settling 7.2 s, 10 fallbacks).
name: ugv-convoy
description: A unicycle leader with two unicycle followers on either side behind it.
duration: 50.0
reference: {speed: 0.05, turn_rates: [[0.0, 0.0], [10.0, 0.02], [20.0, 0.0], [30.0, -0.02], [40.0, 0.0]]}
agents:
- {name: ugv_leader, kind: unicycle, role: leader, position: [0.0, 0.0, 0.0]}
- name: ugv_left
  kind: unicycle
  role: follower
  position: [-0.4, 0.6, 0.0]
  controller: {type: mpc, leader: ugv_leader, desired_bearing: [0.8, -0.6, 0.0]}
- name: ugv_right
  kind: unicycle
  role: follower
  position: [-0.4, -0.6, 0.0]
  controller: {type: mpc, leader: ugv_leader, desired_bearing: [0.8, 0.6, 0.0]}
