"""The float fast paths of the plants, sensors and trackers (compiled or
scalar math) give what the generic numpy paths give: the AutoDiffXd
conversions still run the generic code, so float and AutoDiffXd values
agree, and the trackers match their documented equations."""

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractValue

from bearing_formation.systems.bearing import BearingSensor, bearing
from bearing_formation.systems.quadrotor import (
    QuadrotorParams,
    QuadrotorPlant,
    euler_rates_from_body_rates,
    euler_rates_of_floats,
)
from bearing_formation.systems.tracking import (
    QuadrotorAttitudeThrustController,
    QuadrotorTrackingGains,
    UnicycleTrackingController,
    wrap_angle,
)
from bearing_formation.systems.unicycle import UnicyclePlant


def _fix(system, context, values):
    for k, value in enumerate(values):
        if value is not None:
            system.get_input_port(k).FixValue(context, value)


def _eval_both(system, state, inputs, what):
    """`what(system, context)` on the float system and its AutoDiffXd
    conversion (values), from the same state and inputs."""
    results = []
    for converted in (system, system.ToAutoDiffXd()):
        context = converted.CreateDefaultContext()
        if state is not None:
            context.SetContinuousState(state)
        _fix(converted, context, inputs)
        results.append(np.asarray(ExtractValue(what(converted, context)),
                                  dtype=float).ravel())
    return results


def _quadrotor_state(rng):
    x = rng.normal(size=12)
    x[3:5] = rng.uniform(-1.2, 1.2, size=2)  # clear of pitch = pi/2
    x[5] = rng.uniform(-4, 4)
    return x


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("disturbed", [False, True])
def test_quadrotor_compiled_derivatives_match_the_generic_path(seed,
                                                               disturbed):
    rng = np.random.default_rng(seed)
    plant = QuadrotorPlant(QuadrotorParams())
    x = _quadrotor_state(rng)
    u2 = rng.uniform(0, 1100.0**2, size=4)
    force = rng.normal(size=3) if disturbed else None
    fast, autodiff = _eval_both(
        plant, x, [u2, force],
        lambda s, c: s.EvalTimeDerivatives(c).CopyToVector())
    np.testing.assert_allclose(fast, autodiff, rtol=1e-12, atol=1e-12)
    context = plant.CreateDefaultContext()
    context.SetContinuousState(x)
    _fix(plant, context, [u2, force])
    np.testing.assert_allclose(fast, plant.generic_derivatives(context),
                               rtol=1e-12, atol=1e-12)
    # Hover-free sanity: p' = v whatever the input.
    np.testing.assert_array_equal(fast[0:3], x[6:9])


@pytest.mark.parametrize("seed", range(3))
def test_quadrotor_outputs_match_autodiff(seed):
    rng = np.random.default_rng(seed)
    plant = QuadrotorPlant()
    x = _quadrotor_state(rng)
    u2 = rng.uniform(0, 1100.0**2, size=4)
    for name in ("pose", "velocity", "applied_wrench"):
        fast, autodiff = _eval_both(
            plant, x, [u2, None],
            lambda s, c: s.GetOutputPort(name).Eval(c))
        np.testing.assert_allclose(fast, autodiff, rtol=1e-12, atol=1e-14)
    assert fast[3] == pytest.approx(
        (QuadrotorParams().force_matrix() @ u2)[0], rel=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_euler_rates_of_floats_match_the_array_version(seed):
    rng = np.random.default_rng(seed)
    rpy, w = rng.uniform(-1.2, 1.2, size=3), rng.normal(size=3)
    np.testing.assert_allclose(euler_rates_of_floats(*rpy[:2], *w),
                               euler_rates_from_body_rates(rpy, w),
                               rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("seed", range(4))
def test_unicycle_float_path_matches_autodiff(seed):
    rng = np.random.default_rng(seed)
    plant = UnicyclePlant()
    x = rng.normal(size=3) * [1, 1, 3]
    wheels = rng.uniform(-20, 20, size=2)
    fast, autodiff = _eval_both(
        plant, x, [wheels],
        lambda s, c: s.EvalTimeDerivatives(c).CopyToVector())
    np.testing.assert_allclose(fast, autodiff, rtol=1e-13, atol=1e-15)
    fast, autodiff = _eval_both(
        plant, x, [wheels], lambda s, c: s.GetOutputPort("velocity").Eval(c))
    np.testing.assert_allclose(fast, autodiff, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("noisy", [False, True])
def test_bearing_sensor_float_path_matches_autodiff(seed, noisy):
    rng = np.random.default_rng(seed)
    sensor = BearingSensor(observer="a", neighbors=("b", "c"))
    observer = np.r_[rng.normal(size=3), rng.uniform(-3, 3)]
    neighbors = [np.r_[rng.normal(size=3) + 2.0, 0.0] for _ in range(2)]
    noise = rng.normal(scale=0.05, size=6) if noisy else None
    fast, autodiff = _eval_both(
        sensor, None, [observer, *neighbors, noise],
        lambda s, c: s.get_output_port().Eval(c))
    np.testing.assert_allclose(fast, autodiff, rtol=1e-13, atol=1e-15)
    if not noisy:
        np.testing.assert_allclose(
            fast[3:], bearing(observer[:3], observer[3], neighbors[1][:3]),
            rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("angle", [0.0, np.pi, -np.pi, 3 * np.pi,
                                   -3 * np.pi, 7.5, -7.5, 1e-17, -1e-17,
                                   np.nextafter(np.pi, 4.0)])
def test_wrap_angle_of_a_float_is_the_array_result(angle):
    assert wrap_angle(float(angle)) == wrap_angle(np.array([angle]))[0]
    assert -np.pi <= wrap_angle(float(angle)) <= np.pi  # up to rounding


@pytest.mark.parametrize("seed", range(5))
def test_quadrotor_inner_loop_follows_its_documented_equations(seed):
    rng = np.random.default_rng(seed)
    params, gains = QuadrotorParams(), QuadrotorTrackingGains()
    psi_d = rng.uniform(-3, 3)
    controller = QuadrotorAttitudeThrustController(params, gains, psi_d)
    x = _quadrotor_state(rng)
    command, feedforward = rng.normal(size=3) * 3, rng.normal(size=3)
    context = controller.CreateDefaultContext()
    _fix(controller, context, [x, command, feedforward])
    wrench = controller.get_output_port().Eval(context)
    # Eq. 2.27-2.29 in numpy.
    a, g, tilt = command + feedforward, params.gravity, gains.max_tilt
    roll_d = np.clip((np.sin(psi_d) * a[0] - np.cos(psi_d) * a[1]) / g,
                     -tilt, tilt)
    pitch_d = np.clip((np.cos(psi_d) * a[0] + np.sin(psi_d) * a[1]) / g,
                      -tilt, tilt)
    error = np.array([roll_d, pitch_d, psi_d]) - x[3:6]
    error[2] = np.pi - np.mod(np.pi - error[2], 2 * np.pi)
    rates = euler_rates_from_body_rates(x[3:6], x[9:12])
    torques = np.asarray(params.inertia) * (
        np.asarray(gains.attitude_kp) * error
        - np.asarray(gains.attitude_kd) * rates)
    level = max(np.cos(x[3]) * np.cos(x[4]), np.cos(tilt))
    thrust = max(0.0, params.mass * (g + a[2]) / level)
    np.testing.assert_allclose(wrench, np.append(torques, thrust),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_unicycle_tracker_follows_its_documented_equations(seed):
    rng = np.random.default_rng(seed)
    controller = UnicycleTrackingController()
    state = rng.normal(size=3) * [1, 1, 3]
    pose = np.r_[rng.normal(size=3), rng.uniform(-3, 3)]
    speeds = rng.normal(size=2)
    context = controller.CreateDefaultContext()
    _fix(controller, context, [state, pose, speeds])
    command = controller.get_output_port().Eval(context)
    c, s = np.cos(state[2]), np.sin(state[2])
    e = np.array([[c, s], [-s, c]]) @ (pose[:2] - state[:2])
    e3 = np.pi - np.mod(np.pi - (pose[3] - state[2]), 2 * np.pi)
    g = controller.gains
    np.testing.assert_allclose(
        command, [speeds[0] * np.cos(e3) + g.k1 * e[0],
                  speeds[1] + g.k2 * e[1] + g.k3 * e3], rtol=1e-12,
        atol=1e-12)
