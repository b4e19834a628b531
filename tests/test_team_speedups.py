"""The team's continuous-time path, reorganised for speed, computes what
it computed before, to the bit: the leader's PID with its state projection
against a selector MatrixGain before a plain PID, the reference from its
segments' constants against `UnicycleReference.evaluate`, the plants'
float paths against their documented helpers; and the outputs that
read only their inputs are not invalidated by a time change."""

import numpy as np
import pytest
from pydrake.systems.controllers import PidController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import MatrixGain, Multiplexer

from bearing_formation.systems.mpc.distance import RelativeDistance
from bearing_formation.systems.quadrotor import (
    QuadrotorParams,
    QuadrotorPlant,
    velocity_from_state,
)
from bearing_formation.systems.reference import (
    THESIS_TURN_RATES,
    ReferenceTrajectory,
    UnicycleReference,
)
from bearing_formation.systems.tracking import (
    QuadrotorAttitudeThrustController,
    QuadrotorTrackingGains,
    UnicycleTrackingController,
    make_quadrotor_tracking_controller,
    position_velocity_selection,
)
from bearing_formation.systems.unicycle import UnicyclePlant, UnicycleParams


def _selector_then_pid(params, gains, desired_yaw):
    """The cascade as it was built before: a MatrixGain picking [p, v],
    then a PidController without projection."""
    builder = DiagramBuilder()
    select = builder.AddSystem(MatrixGain(position_velocity_selection()))
    desired = builder.AddSystem(Multiplexer([3, 3]))
    pid = builder.AddSystem(PidController(
        np.asarray(gains.position_kp, dtype=float),
        np.asarray(gains.position_ki, dtype=float),
        np.asarray(gains.position_kd, dtype=float)))
    inner = builder.AddSystem(
        QuadrotorAttitudeThrustController(params, gains, desired_yaw))
    builder.Connect(select.get_output_port(),
                    pid.get_input_port_estimated_state())
    builder.Connect(desired.get_output_port(),
                    pid.get_input_port_desired_state())
    builder.Connect(pid.get_output_port_control(),
                    inner.GetInputPort("acceleration_command"))
    state = builder.ExportInput(select.get_input_port(), "state")
    builder.ConnectInput(state, inner.GetInputPort("state"))
    builder.ExportInput(desired.get_input_port(0), "reference_position")
    builder.ExportInput(desired.get_input_port(1), "reference_velocity")
    builder.ExportInput(inner.GetInputPort("feedforward_acceleration"),
                        "reference_acceleration")
    builder.ExportOutput(inner.get_output_port(), "wrench")
    return builder.Build()


@pytest.mark.parametrize("seed", range(6))
def test_pid_state_projection_gives_the_selector_cascade_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    params, gains = QuadrotorParams(), QuadrotorTrackingGains()
    yaw = rng.uniform(-3, 3)
    new = make_quadrotor_tracking_controller(params, gains, yaw)
    old = _selector_then_pid(params, gains, yaw)
    x = rng.normal(size=12)
    x[3:5] = rng.uniform(-1.2, 1.2, size=2)
    signals = {"state": x,
               "reference_position": rng.normal(size=3) * 5,
               "reference_velocity": rng.normal(size=3),
               "reference_acceleration": rng.normal(size=3)}
    integral = rng.normal(size=3)
    results = []
    for diagram in (new, old):
        context = diagram.CreateDefaultContext()
        context.SetContinuousState(integral)
        for name, value in signals.items():
            diagram.GetInputPort(name).FixValue(context, value)
        results.append((
            diagram.GetOutputPort("wrench").Eval(context).copy(),
            diagram.EvalTimeDerivatives(context).CopyToVector()))
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_array_equal(results[0][1], results[1][1])
    # The PID integrates the position error: p_ref - p.
    np.testing.assert_array_equal(
        results[0][1], signals["reference_position"] - x[0:3])


@pytest.mark.parametrize("reference", [
    UnicycleReference(),
    UnicycleReference(altitude=2.0, start=(0.5, -1.0, 2.5)),
    # A rate below the straight-line threshold, a straight and a turn.
    UnicycleReference(speed=0.3, start=(1.0, 2.0, 3.0), turn_rates=(
        (0.0, 0.5), (3.0, -1e-13), (4.0, 0.0), (7.0, 2.0))),
])
def test_reference_trajectory_is_evaluate_to_the_bit(reference):
    system = ReferenceTrajectory(reference)
    context = system.CreateDefaultContext()
    starts = [t for t, _ in reference.turn_rates]
    times = np.concatenate([
        np.random.default_rng(0).uniform(-1.0, 60.0, 400),
        starts, np.nextafter(starts, -np.inf), np.nextafter(starts, np.inf),
        [-0.0, 1e5]])
    for t in times:
        context.SetTime(t)
        position, velocity, acceleration, heading, v, w = \
            reference.evaluate(t)
        expected = np.concatenate([position, velocity, acceleration,
                                   position, [heading, v, w]])
        np.testing.assert_array_equal(
            system.get_output_port().Eval(context), expected,
            err_msg=f"t = {t!r}")


def test_thesis_reference_passes_its_knots():
    reference = UnicycleReference(turn_rates=THESIS_TURN_RATES)
    system = ReferenceTrajectory(reference)
    context = system.CreateDefaultContext()
    for (t, _), knot in zip(reference.turn_rates, reference._knots):
        context.SetTime(t)
        value = system.get_output_port().Eval(context)
        np.testing.assert_array_equal(value[[9, 10, 12]], knot)


@pytest.mark.parametrize("seed", range(5))
def test_quadrotor_float_velocity_is_velocity_from_state(seed):
    rng = np.random.default_rng(seed)
    plant = QuadrotorPlant()
    context = plant.CreateDefaultContext()
    x = rng.normal(size=12)
    x[3:5] = rng.uniform(-1.2, 1.2, size=2)
    context.SetContinuousState(x)
    np.testing.assert_array_equal(
        plant.GetOutputPort("velocity").Eval(context),
        velocity_from_state(x))


@pytest.mark.parametrize("seed", range(5))
def test_unicycle_float_derivatives_are_its_world_velocity(seed):
    rng = np.random.default_rng(seed)
    params = UnicycleParams()
    plant = UnicyclePlant(params)
    context = plant.CreateDefaultContext()
    x = rng.normal(size=3) * [1, 1, 3]
    wheels = rng.uniform(-20, 20, size=2)
    context.SetContinuousState(x)
    plant.get_input_port().FixValue(context, wheels)
    xdot = plant.EvalTimeDerivatives(context).CopyToVector()
    velocity = plant.GetOutputPort("velocity").Eval(context)
    np.testing.assert_array_equal(xdot, velocity[[0, 1, 3]])
    v, w = params.wheel_speeds_to_command() @ wheels
    np.testing.assert_allclose(
        xdot, [v * np.cos(x[2]), v * np.sin(x[2]), w], rtol=1e-14,
        atol=1e-15)


@pytest.mark.parametrize("make, inputs", [
    (RelativeDistance, [np.zeros(4), np.array([1.0, 2.0, 2.0, 0.0])]),
    (UnicycleTrackingController, [np.zeros(3), np.ones(4), np.ones(2)]),
    (QuadrotorAttitudeThrustController,
     [np.zeros(12), np.ones(3), np.zeros(3)]),
])
def test_outputs_of_inputs_only_stay_cached_when_time_moves(make, inputs):
    system = make()
    context = system.CreateDefaultContext()
    for k, value in enumerate(inputs):
        system.get_input_port(k).FixValue(context, value)
    port = system.get_output_port()
    entry = port.cache_entry()
    before = port.Eval(context).copy()
    context.SetTime(1.25)  # an integrator stage's time
    assert not entry.is_out_of_date(context)
    system.get_input_port(0).FixValue(context, inputs[0] + 0.5)
    assert entry.is_out_of_date(context)
    assert not np.array_equal(port.Eval(context), before)
