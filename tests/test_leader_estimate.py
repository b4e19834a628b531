"""The leader-velocity fusion of the unicycle follower (noisy links)."""

import numpy as np
import pytest

from bearing_formation.systems.mpc.leader_estimate import LeaderVelocityFusion
from bearing_formation.systems.mpc.unicycle_follower import UnicycleFollowerMpc


def _circle(t, radius=2.5, speed=0.05):
    rate = speed / radius
    position = np.array([radius * np.sin(rate * t),
                         radius * (1.0 - np.cos(rate * t)), 2.0])
    velocity = speed * np.array([np.cos(rate * t), np.sin(rate * t), 0.0])
    return position, velocity


def test_fusion_recovers_a_turning_leader_from_a_link_twenty_times_noisier():
    h = 0.001
    fusion = LeaderVelocityFusion(h, (1.0, 1.0, 0.0))
    rng = np.random.default_rng(3)
    low_pass = None
    fused_errors, filtered_errors = [], []
    for k in range(20000):
        p_l, v_l = _circle(k * h)
        message = v_l + rng.normal(size=3) * [1.0, 1.0, 0.0]
        if k == 0:
            p, v, low_pass = p_l.copy(), message.copy(), message.copy()
        else:
            p, v = fusion.update(p, v, p_l, message)
            low_pass += h / (5.0 + h) * (message - low_pass)  # tau = 5 s
        if k * h > 5.0:
            fused_errors.append(np.linalg.norm(v - v_l))
            filtered_errors.append(np.linalg.norm(low_pass - v_l))
    # Under 4 % of the leader's 0.05 m/s, where averaging the messages over
    # 5 s is off by a quarter of it.
    assert max(fused_errors) < 0.002
    assert max(filtered_errors) > 5 * max(fused_errors)


def test_a_noise_free_axis_follows_the_message():
    fusion = LeaderVelocityFusion(0.001, (1.0, 0.0, 0.0))
    p, v = fusion.update(np.zeros(3), np.zeros(3), np.zeros(3),
                         np.array([0.3, 0.3, 0.3]))
    # x trusts the (unchanged) seen position, y and z the exact message.
    assert v[0] < 0.01
    np.testing.assert_allclose(v[1:], 0.3, rtol=0.05)


@pytest.mark.parametrize("kwargs, word", [
    (dict(period=0.0, velocity_sigma=(1, 1, 0)), "period"),
    (dict(period=0.001, velocity_sigma=(1, -1, 0)), "velocity_sigma"),
    (dict(period=0.001, velocity_sigma=(1, 1)), "velocity_sigma"),
    (dict(period=0.001, velocity_sigma=(1, 1, 0), position_sigma=np.nan),
     "position_sigma"),
    (dict(period=0.001, velocity_sigma=(1, 1, 0), acceleration_sigma=-1),
     "acceleration_sigma"),
])
def test_bad_fusion_settings_are_named(kwargs, word):
    with pytest.raises(ValueError, match=word):
        LeaderVelocityFusion(**kwargs)


def test_unicycle_follower_uses_the_fused_velocity_in_its_problem():
    from bearing_formation.systems.bearing import rotation_z
    mpc = UnicycleFollowerMpc(horizon=10, leader_velocity_noise=(1, 1, 0))
    context = mpc.CreateDefaultContext()
    g = np.array([0.6, 0.6, 0.52]) / np.linalg.norm([0.6, 0.6, 0.52])
    d = 3.0
    pose = np.array([1.0, -1.0, 0.0, 0.3])
    seen = pose[:3] + d * rotation_z(pose[3]) @ g
    mpc.get_input_port(0).FixValue(context, pose)
    mpc.get_input_port(1).FixValue(context, g)
    mpc.get_input_port(3).FixValue(context, [d])
    # The leader stands still; the link says so with sigma = 1 m/s.
    rng = np.random.default_rng(0)
    discrete = context.get_mutable_discrete_state()
    for _ in range(3000):
        mpc.get_input_port(2).FixValue(
            context, np.concatenate([rng.normal(size=2), [0, 0, 0]]))
        mpc.update_extra_state(context, discrete)
    state = discrete.get_vector(mpc._leader_index).get_value()
    np.testing.assert_allclose(state[6:9], seen, atol=1e-3)
    assert np.linalg.norm(state[1:4]) < 0.01
    # The MPC's problem predicts with the fused velocity, not the message.
    _, params, _ = mpc.read_problem(context)
    np.testing.assert_allclose(params["leader_velocity"][0], state[1:4])
    with pytest.raises(ValueError, match="velocity_sigma"):
        UnicycleFollowerMpc(horizon=10, leader_velocity_noise=(1, 1))
