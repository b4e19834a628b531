import numpy as np
import pytest

from bearing_formation.systems.distance_follower import (
    DistanceFollowerController,
    DistanceFollowerGains,
    polar_coordinates,
    polar_rates,
)


def _advance(pose, v, w, h):
    x, y, z, theta = pose
    return np.array([x + h * v * np.cos(theta), y + h * v * np.sin(theta),
                     z, theta + h * w])


@pytest.mark.parametrize("seed", range(5))
def test_polar_kinematics_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    follower = np.array([*rng.normal(size=2), 0.0, rng.uniform(-3, 3)])
    leader = np.array([*rng.normal(size=2) + 2.0, 0.0, rng.uniform(-3, 3)])
    vf, wf, vl, wl = rng.normal(size=4)
    h = 1e-7
    before = np.array(polar_coordinates(follower, leader))
    after = np.array(polar_coordinates(_advance(follower, vf, wf, h),
                                       _advance(leader, vl, wl, h)))
    np.testing.assert_allclose((after - before) / h,
                               polar_rates(*before, (vf, wf), (vl, wl)),
                               rtol=1e-5, atol=1e-6)


def test_law_imposes_the_commanded_polar_rates():
    gains = DistanceFollowerGains(singularity_damping=1e-9)
    controller = DistanceFollowerController(gains)
    follower = np.array([0.0, 0.0, 0.0, 0.2])
    leader = np.array([0.5, 0.3, 0.0, 0.1])
    leader_velocity = np.array([0.05 * np.cos(0.1), 0.05 * np.sin(0.1), 0.0,
                                0.02])
    v, w = controller.command(follower, leader, leader_velocity)
    rho, alpha, phi = polar_coordinates(follower, leader)
    rates = polar_rates(rho, alpha, phi, (v, w), (0.05, 0.02))
    np.testing.assert_allclose(rates[0], gains.gain * (0.3 - rho), rtol=1e-6)
    np.testing.assert_allclose(rates[1], gains.gain * (np.pi / 6 - alpha),
                               rtol=1e-6)


def test_bad_gains_raise():
    with pytest.raises(ValueError, match="desired_distance"):
        DistanceFollowerGains(desired_distance=-0.3).validate()
    with pytest.raises(ValueError, match="desired_angle"):
        DistanceFollowerGains(desired_angle=np.pi / 2).validate()
