import dataclasses

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from bearing_formation.systems.unicycle import UnicycleParams, UnicyclePlant, make_unicycle


def test_kinematics_follow_eq_2_4_and_2_5():
    plant = UnicyclePlant()
    context = plant.CreateDefaultContext()
    context.SetContinuousState([1.0, 2.0, 0.7])
    plant.get_input_port().FixValue(context, [12.0, 8.0])
    v, w = 0.02 * 20 / 2, 0.02 * 4 / 0.2
    np.testing.assert_allclose(
        plant.EvalTimeDerivatives(context).CopyToVector(),
        [v * np.cos(0.7), v * np.sin(0.7), w])
    np.testing.assert_allclose(plant.GetOutputPort("pose").Eval(context),
                               [1.0, 2.0, 0.0, 0.7])
    np.testing.assert_allclose(plant.GetOutputPort("velocity").Eval(context),
                               [v * np.cos(0.7), v * np.sin(0.7), 0.0, w])


def test_command_mapping_inverts_eq_2_5():
    params = UnicycleParams()
    M = params.command_to_wheel_speeds()
    np.testing.assert_allclose(params.wheel_speeds_to_command() @ M,
                               np.eye(2), atol=1e-12)
    assert params.max_speed == pytest.approx(0.4)
    assert params.max_turn_rate == pytest.approx(4.0)


def test_wheel_chain_saturates_then_low_pass_filters():
    unicycle = make_unicycle()
    simulator = Simulator(unicycle)
    context = simulator.get_mutable_context()
    # v = 1 m/s asks 50 rad/s on both wheels: saturated at 20.
    unicycle.get_input_port().FixValue(context, [1.0, 0.0])
    simulator.AdvanceTo(0.01)  # one time constant
    wheels = unicycle.GetOutputPort("wheel_speeds").Eval(context)
    np.testing.assert_allclose(wheels, 20.0 * (1 - np.exp(-1.0)), rtol=1e-3)
    simulator.AdvanceTo(0.2)
    wheels = unicycle.GetOutputPort("wheel_speeds").Eval(context)
    np.testing.assert_allclose(wheels, 20.0, rtol=1e-6)
    assert np.all(np.abs(wheels) <= 20.0 + 1e-9)


def test_unicycle_converts_to_autodiff_and_symbolic():
    unicycle = make_unicycle()
    assert unicycle.ToAutoDiffXd() is not None
    assert unicycle.ToSymbolic() is not None
    plant = UnicyclePlant()
    assert not plant.HasDirectFeedthrough(0, plant.GetOutputPort(
        "state").get_index())


@pytest.mark.parametrize("field", ["wheel_radius", "wheel_distance",
                                   "wheel_speed_limit",
                                   "filter_time_constant"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_bad_parameters_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(UnicycleParams(), **{field: value}).validate()
