import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd
from pydrake.math import RollPitchYaw
from pydrake.systems.primitives import Linearize

from bearing_formation.systems.quadrotor import (
    QuadrotorParams,
    QuadrotorPlant,
    euler_rates_from_body_rates,
    make_quadrotor,
    make_wrench_mapper,
    mapper_clips,
)

TABLE_2_2_MAPPER = np.array([
    [-2.0385e5, -3.2929e5, -6.7950e5, 4.2808e4],
    [2.0385e5, 3.2929e5, -7.4745e5, 4.2808e4],
    [2.0385e5, -3.2929e5, 6.7950e5, 4.2808e4],
    [-2.0385e5, 3.2929e5, 7.4745e5, 4.2808e4],
])
TABLE_2_2_MOMENTS = np.array([
    [-1.2848e-6, 1.1680e-6, 1.2848e-6, -1.1680e-6],
    [-7.5920e-7, 7.5920e-7, -7.5920e-7, 7.5920e-7],
    [-3.5040e-7, -3.5040e-7, 3.5040e-7, 3.5040e-7],
])


def test_force_matrix_and_wrench_mapper_match_table_2_2():
    params = QuadrotorParams()
    F = params.force_matrix()
    np.testing.assert_allclose(F[0], np.full(4, 5.84e-6), rtol=1e-12)
    np.testing.assert_allclose(F[1:], TABLE_2_2_MOMENTS, rtol=5e-4)
    np.testing.assert_allclose(params.wrench_mapper_matrix(),
                               TABLE_2_2_MAPPER, rtol=5e-4)


def _plant_context(plant, x, u2, force=None):
    context = plant.CreateDefaultContext()
    context.SetContinuousState(x)
    plant.get_input_port(0).FixValue(context, u2)
    if force is not None:
        plant.GetInputPort("disturbance_force").FixValue(context, force)
    return context


def test_hover_thrust_balances_gravity():
    params = QuadrotorParams()
    assert params.hover_thrust == pytest.approx(14.715)
    mapper = make_wrench_mapper(params)
    context = mapper.CreateDefaultContext()
    mapper.get_input_port().FixValue(context, [0, 0, 0, params.hover_thrust])
    u2 = mapper.get_output_port().Eval(context)
    np.testing.assert_allclose(np.sqrt(u2), 793.7, atol=0.05)
    plant = QuadrotorPlant(params)
    x = np.zeros(12)
    x[2] = 1.0
    xdot = plant.EvalTimeDerivatives(_plant_context(plant, x, u2)) \
        .CopyToVector()
    np.testing.assert_allclose(xdot, np.zeros(12), atol=1e-12)
    assert params.max_total_thrust == pytest.approx(28.2656, rel=1e-4)


def test_wrench_mapper_clips_rotor_speeds():
    mapper = make_wrench_mapper()
    context = mapper.CreateDefaultContext()
    mapper.get_input_port().FixValue(context, [0, 0, 0, 100.0])
    np.testing.assert_allclose(mapper.get_output_port().Eval(context),
                               np.full(4, 1100.0**2))
    mapper.get_input_port().FixValue(context, [0, 0, 5.0, 0.0])
    assert np.all(mapper.get_output_port().Eval(context) >= 0.0)


def test_mapper_clips_says_when_the_mapper_changes_the_wrench():
    params = QuadrotorParams()
    mapper = make_wrench_mapper(params)
    context = mapper.CreateDefaultContext()
    wrenches = np.array([[0, 0, 0, 14.715], [0, 0, 1.0, 14.715],
                         [0, 0, 0.3, 14.715], [0, 0, 0, 28.0],
                         [0, 0, 0, 28.5], [0.5, -0.3, 0.1, 10.0]]).T
    clipped = []
    for wrench in wrenches.T:
        mapper.get_input_port().FixValue(context, wrench)
        speeds = mapper.get_output_port().Eval(context)
        clipped.append(not np.allclose(
            speeds, params.wrench_mapper_matrix() @ wrench, rtol=1e-9))
    np.testing.assert_array_equal(mapper_clips(params, wrenches), clipped)
    assert clipped == [False, True, False, False, True, False]
    with pytest.raises(ValueError, match=r"shape \(4, n\)"):
        mapper_clips(params, np.zeros(4))
    with pytest.raises(ValueError, match="tolerance"):
        mapper_clips(params, wrenches, tolerance=-1.0)


def test_derivatives_match_hand_derived_values_at_random_states():
    params = QuadrotorParams()
    plant = QuadrotorPlant(params)
    rng = np.random.default_rng(3)
    J = np.diag(params.inertia)
    for _ in range(5):
        x = rng.normal(size=12) * 0.4
        u2 = rng.uniform(3e5, 9e5, size=4)
        f_d = rng.normal(size=3)
        xdot = plant.EvalTimeDerivatives(
            _plant_context(plant, x, u2, f_d)).CopyToVector()
        T_tau = params.force_matrix() @ u2
        phi, theta, psi = x[3:6]
        c, s = np.cos, np.sin
        R = np.array([
            [c(theta) * c(psi), s(phi) * s(theta) * c(psi) - c(phi) * s(psi),
             c(phi) * s(theta) * c(psi) + s(phi) * s(psi)],
            [c(theta) * s(psi), s(phi) * s(theta) * s(psi) + c(phi) * c(psi),
             c(phi) * s(theta) * s(psi) - s(phi) * c(psi)],
            [-s(theta), s(phi) * c(theta), c(phi) * c(theta)]])
        w = x[9:12]
        np.testing.assert_allclose(xdot[0:3], x[6:9])
        np.testing.assert_allclose(
            xdot[6:9], (R @ [0, 0, T_tau[0]] + f_d) / params.mass
            - [0, 0, 9.81], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            xdot[9:12], np.linalg.solve(J, T_tau[1:] - np.cross(w, J @ w)),
            rtol=1e-12, atol=1e-12)


def test_euler_rates_are_consistent_with_the_rotation_matrix():
    # Integrate R' = R [w]x for a tiny step and compare the rpy change.
    rng = np.random.default_rng(4)
    h = 1e-6
    for _ in range(5):
        rpy = rng.uniform(-0.6, 0.6, size=3)
        w = rng.normal(size=3)
        R0 = RollPitchYaw(rpy).ToRotationMatrix().matrix()
        wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        from scipy.linalg import expm
        R1 = R0 @ expm(wx * h)
        from pydrake.math import RotationMatrix
        rpy1 = RollPitchYaw(RotationMatrix(R1)).vector()
        np.testing.assert_allclose((rpy1 - rpy) / h,
                                   euler_rates_from_body_rates(rpy, w),
                                   rtol=1e-4, atol=1e-5)
        expected = RollPitchYaw(rpy).CalcRpyDtFromAngularVelocityInChild(w)
        np.testing.assert_allclose(euler_rates_from_body_rates(rpy, w),
                                   expected, rtol=1e-12)


def test_plant_converts_to_autodiff_and_symbolic():
    plant = QuadrotorPlant()
    ad = plant.ToAutoDiffXd()
    context = ad.CreateDefaultContext()
    x = [AutoDiffXd(v, np.eye(12)[i]) for i, v in enumerate(np.zeros(12))]
    context.SetContinuousState(x)
    ad.get_input_port(0).FixValue(context, [AutoDiffXd(6e5)] * 4)
    xdot = ad.EvalTimeDerivatives(context).CopyToVector()
    # d(v_dot)/d(roll): gravity tilt at 4 * cf * 6e5 / m.
    T = 4 * 5.84e-6 * 6e5
    np.testing.assert_allclose(xdot[7].derivatives()[3], -T / 1.5)
    assert plant.ToSymbolic() is not None


def test_linearization_at_hover_has_the_expected_structure():
    params = QuadrotorParams()
    plant = QuadrotorPlant(params)
    u2 = params.wrench_mapper_matrix() @ [0, 0, 0, params.hover_thrust]
    context = _plant_context(plant, np.zeros(12), u2)
    plant.GetInputPort("disturbance_force").FixValue(context, np.zeros(3))
    lin = Linearize(plant, context,
                    input_port_index=plant.get_input_port(0).get_index(),
                    output_port_index=plant.GetOutputPort("state").get_index())
    A, B = lin.A(), lin.B()
    np.testing.assert_allclose(A[0:3, 6:9], np.eye(3))
    np.testing.assert_allclose(A[3:6, 9:12], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(A[6:9, 3:6],
                               [[0, 9.81, 0], [-9.81, 0, 0], [0, 0, 0]],
                               atol=1e-9)
    np.testing.assert_allclose(B[8], np.full(4, 5.84e-6 / 1.5))
    np.testing.assert_allclose(B[9:12], np.diag(1 / np.array(params.inertia))
                               @ params.force_matrix()[1:], rtol=1e-9)
    mask = np.ones((12, 12), dtype=bool)
    mask[0:3, 6:9] = mask[3:6, 9:12] = mask[6:8, 3:5] = False
    np.testing.assert_allclose(A[mask], 0.0, atol=1e-9)


def test_quadrotor_diagram_ports():
    quad = make_quadrotor()
    assert quad.get_input_port(0).get_name() == "wrench"
    assert quad.GetInputPort("disturbance_force").size() == 3
    for name, size in (("state", 12), ("pose", 4), ("velocity", 4),
                       ("applied_wrench", 4), ("rotor_speeds_squared", 4)):
        assert quad.GetOutputPort(name).size() == size
    plant = QuadrotorPlant()
    assert not plant.HasDirectFeedthrough(0, 0)


@pytest.mark.parametrize("field, value", [
    ("mass", -1.0), ("mass", float("nan")), ("inertia", (1.0, 0.0, 1.0)),
    ("max_rotor_speed", 0.0), ("spin_directions", (1, 1, 1, 2)),
    ("rotor_positions", ((0.1, 0.1),) * 3)])
def test_bad_parameters_raise_naming_the_field(field, value):
    import dataclasses
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(QuadrotorParams(), **{field: value}).validate()
