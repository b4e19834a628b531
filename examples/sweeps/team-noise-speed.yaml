# The noisy team (Sec. 5.5) at random leader speeds and bearing noise
# levels, the noise drawn from each run's seed.
# formation sweep examples/sweeps/team-noise-speed.yaml --out out/noise
name: team-noise, leader speed and bearing noise
scenario: team-noise
duration: 20.0
seeds: [1, 2]
random:
  count: 6
  seed: 7
  parameters:
    reference.speed: {uniform: [0.03, 0.08]}
    noise.bearing: {log_uniform: [1.0e-4, 1.0e-2]}
