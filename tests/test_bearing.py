import warnings

import numpy as np
import pytest

from bearing_formation.systems.bearing import (
    BearingSensor,
    bearing,
    bearing_rate,
    normalized_desired_bearing,
)


@pytest.mark.parametrize("seed", range(6))
def test_bearing_rate_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    p_i, p_j = rng.normal(size=3), rng.normal(size=3) + 1.0
    v_i, v_j = rng.normal(size=3), rng.normal(size=3)
    psi, psi_dot = rng.uniform(-3, 3), rng.normal()
    h = 1e-7
    g0 = bearing(p_i, psi, p_j)
    g1 = bearing(p_i + h * v_i, psi + h * psi_dot, p_j + h * v_j)
    np.testing.assert_allclose(
        (g1 - g0) / h, bearing_rate(p_i, psi, v_i, psi_dot, p_j, v_j),
        rtol=1e-5, atol=1e-6)
    assert np.linalg.norm(g0) == pytest.approx(1.0)


def test_bearing_is_expressed_in_the_heading_frame():
    # Leader straight ahead of an observer facing +y.
    np.testing.assert_allclose(bearing([0, 0, 0], np.pi / 2, [0, 2, 0]),
                               [1, 0, 0], atol=1e-15)


def _sensor_context(sensor, observer, neighbors):
    context = sensor.CreateDefaultContext()
    sensor.get_input_port(0).FixValue(context, observer)
    for k, pose in enumerate(neighbors):
        sensor.GetInputPort(f"neighbor_pose_{k}").FixValue(context, pose)
    return context


def test_sensor_stacks_unit_bearings_and_applies_noise():
    sensor = BearingSensor(observer="a", neighbors=("b", "c"))
    context = _sensor_context(sensor, [0, 0, 0, 0.3],
                              [[1, 0, 0, 0], [0, 0, 2, 1]])
    out = sensor.get_output_port().Eval(context)
    np.testing.assert_allclose(out[:3], bearing([0, 0, 0], 0.3, [1, 0, 0]))
    np.testing.assert_allclose(out[3:], [0, 0, 1], atol=1e-15)
    sensor.GetInputPort("noise").FixValue(context, [0, 0.1, 0, 0, 0, 0])
    noisy = sensor.get_output_port().Eval(context)
    assert np.linalg.norm(noisy[:3]) == pytest.approx(1.0)
    assert not np.allclose(noisy[:3], out[:3])


def test_sensor_raises_when_agents_meet():
    sensor = BearingSensor(observer="ugv_1", neighbors=("uav_leader",),
                           min_distance=0.01)
    context = _sensor_context(sensor, [1, 1, 0, 0], [[1, 1, 0.001, 0]])
    context.SetTime(3.25)
    with pytest.raises(RuntimeError, match=r"ugv_1 and uav_leader.*3\.25"):
        sensor.get_output_port().Eval(context)


def test_sensor_converts_to_autodiff_and_symbolic():
    sensor = BearingSensor(observer="a", neighbors=("b",))
    assert sensor.ToAutoDiffXd() is not None
    assert sensor.ToSymbolic() is not None


def test_desired_bearing_is_normalised_with_a_warning():
    with pytest.warns(UserWarning, match="norm 0.995"):
        g = normalized_desired_bearing([0.6, 0.6, 0.52])
    assert np.linalg.norm(g) == pytest.approx(1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        normalized_desired_bearing([1.0, 0.0, 0.0])
    for bad in ([0, 0, 0], [np.nan, 1, 0], [1, 0]):
        with pytest.raises(ValueError, match="desired bearing"):
            normalized_desired_bearing(bad)
