# Monte Carlo over the start of the unicycle follower below the quadrotor
# leader: 20 seeds, each a different start within +-0.1 m in x and y.
# formation sweep examples/sweeps/uav-ugv-monte-carlo.yaml --out out/mc
name: uav-ugv Monte Carlo
scenario: uav-ugv
duration: 20.0
seeds: {count: 20, start: 1}
perturb:
  ugv_1: {uniform_box: [0.1, 0.1, 0.0]}
