# The unicycle follower's guidance gain k (bearing_velocity_gain) and the
# distance source, a grid of 3 x 2 points over two seeds.
# formation sweep examples/sweeps/ugv-ugv-guidance-gain.yaml --out out/k
name: ugv-ugv guidance gain
scenario: ugv-ugv
duration: 20.0
seeds: [1, 2]
grid:
  agents[1].controller.bearing_velocity_gain: [0.25, 0.5, 1.0]
  agents[1].controller.distance: ["true", estimated]
