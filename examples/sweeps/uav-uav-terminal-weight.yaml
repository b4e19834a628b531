# The quadrotor follower's terminal bearing weight G (README, "Quadrotor
# follower"): which G settles fastest, over three starts of the follower.
# formation sweep examples/sweeps/uav-uav-terminal-weight.yaml --out out/g
name: uav-uav terminal weight G
scenario: uav-uav
duration: 30.0
seeds: [1, 2, 3]
grid:
  agents[uav_follower].controller.weights.G: [2.0e4, 5.0e4, 7.0e4, 8.0e4]
perturb:
  uav_follower: {uniform_box: [0.02, 0.02, 0.02]}
