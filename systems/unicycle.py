"""Unicycle ground robot (UGV): kinematics, wheel-speed mapping and the
actuator chain of the thesis (Sec. 2.1.3, Table 2.1)."""

import dataclasses
import math

import numpy as np
from pydrake.systems.framework import (
    ContinuousStateIndex,
    DiagramBuilder,
    LeafSystem_,
)
from pydrake.systems.primitives import (
    FirstOrderLowPassFilter,
    MatrixGain,
    Saturation,
)
from pydrake.systems.scalar_conversion import TemplateSystem

from bearing_formation.systems.checks import initial_state_vector, require_positive

UNICYCLE_STATE_SIZE = 3  # x, y, theta


@dataclasses.dataclass(frozen=True)
class UnicycleParams:
    """Physical parameters of the unicycle (Table 2.1 defaults)."""

    wheel_radius: float = 0.02  # r [m]
    wheel_distance: float = 0.2  # d [m]
    wheel_speed_limit: float = 20.0  # |w_R|, |w_L| <= limit [rad/s]
    filter_time_constant: float = 0.01  # Td of the wheel low-pass [s]

    def validate(self):
        for field in dataclasses.fields(self):
            require_positive(field.name, getattr(self, field.name))
        return self

    def command_to_wheel_speeds(self):
        """Matrix M with [w_R, w_L] = M [v, w] (inverse of Eq. 2.5)."""
        r, d = self.wheel_radius, self.wheel_distance
        return np.array([[1.0 / r, d / (2.0 * r)], [1.0 / r, -d / (2.0 * r)]])

    def wheel_speeds_to_command(self):
        """Matrix with [v, w] = M [w_R, w_L] (Eq. 2.5)."""
        r, d = self.wheel_radius, self.wheel_distance
        return np.array([[r / 2.0, r / 2.0], [r / d, -r / d]])

    @property
    def max_speed(self):
        return self.wheel_radius * self.wheel_speed_limit

    @property
    def max_turn_rate(self):
        return 2.0 * self.wheel_radius * self.wheel_speed_limit \
            / self.wheel_distance


@TemplateSystem.define("UnicyclePlant_")
def UnicyclePlant_(T):

    class Impl(LeafSystem_[T]):
        """Unicycle kinematics driven by its two wheel speeds.

        .. pydrake_system::

            name: UnicyclePlant
            input_ports:
            - wheel_speeds
            output_ports:
            - state
            - pose
            - velocity

        State ``[x, y, theta]``. Input ``wheel_speeds = [w_R, w_L]`` [rad/s].
        With v = r (w_R + w_L) / 2 and w = r (w_R - w_L) / d (Eq. 2.5):
        x' = v cos(theta), y' = v sin(theta), theta' = w (Eq. 2.4).

        ``pose = [x, y, 0, theta]`` (position and heading, the layout every
        agent shares); ``velocity = [x', y', 0, theta']`` is direct
        feedthrough of the wheel speeds. Supports double, AutoDiffXd and
        Expression. ``initial_state`` (default zeros) is the state of a new
        context.
        """

        def _construct(self, params=None, initial_state=None,
                       converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.params = (params or UnicycleParams()).validate()
            self._to_command = self.params.wheel_speeds_to_command()
            self.initial_state = initial_state
            self.DeclareContinuousState(
                initial_state_vector(T, "initial_state", initial_state,
                                     UNICYCLE_STATE_SIZE),
                0, 0, UNICYCLE_STATE_SIZE)
            wheels = self.DeclareVectorInputPort("wheel_speeds", 2)
            self._wheels = wheels  # kept: get_input_port costs 2 us
            self._to_command_rows = self._to_command.tolist()
            self.DeclareStateOutputPort("state", ContinuousStateIndex(0))
            self.DeclareVectorOutputPort(
                "pose", 4, self._calc_pose,
                prerequisites_of_calc={self.all_state_ticket()})
            self.DeclareVectorOutputPort(
                "velocity", 4, self._calc_velocity,
                prerequisites_of_calc={
                    self.all_state_ticket(),
                    self.input_port_ticket(wheels.get_index())})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.params, other.initial_state,
                            converter=converter)

        def _world_velocity(self, context):
            state = context.get_continuous_state_vector()
            wheels = self._wheels.Eval(context)
            if T is float:  # scalars through math: a fifth of the cost
                right, left = wheels.tolist()
                (a, b), (c, d) = self._to_command_rows
                v, w = a * right + b * left, c * right + d * left
                theta = state.GetAtIndex(2)
                return np.array([v * math.cos(theta), v * math.sin(theta),
                                 w])
            v, w = self._to_command @ wheels
            theta = state.GetAtIndex(2)
            return np.array([v * np.cos(theta), v * np.sin(theta), w])

        def DoCalcTimeDerivatives(self, context, derivatives):
            derivatives.SetFromVector(self._world_velocity(context))

        def _calc_pose(self, context, output):
            x = context.get_continuous_state_vector().CopyToVector()
            output.SetFromVector(np.array([x[0], x[1], 0.0 * x[0], x[2]]))

        def _calc_velocity(self, context, output):
            xd, yd, wd = self._world_velocity(context)
            output.SetFromVector(np.array([xd, yd, 0.0 * xd, wd]))

    return Impl


UnicyclePlant = UnicyclePlant_[None]


def make_unicycle(params=None, name="unicycle", initial_state=None,
                  wheel_limit=None):
    """The unicycle with the thesis' actuator chain, as one Diagram.

    .. pydrake_system::

        name: unicycle
        input_ports:
        - command
        output_ports:
        - state
        - pose
        - velocity
        - wheel_speeds

    ``command = [v, w]`` -> wheel speeds (``MatrixGain``, inverse of Eq. 2.5)
    -> ``Saturation`` to +-wheel_speed_limit -> ``FirstOrderLowPassFilter``
    (Td) -> ``UnicyclePlant``; ``pose`` is the plant's, selected from
    ``state`` by a ``MatrixGain``. ``wheel_speeds`` is the filtered signal that
    reaches the plant. The filter's state starts at zero (wheels at rest).
    ``initial_state`` ``[x, y, theta]`` is the plant's default state. The
    diagram converts to AutoDiffXd and Expression. ``wheel_limit``, a pair
    (limit, start), adds a `WheelLimit` fault after the saturation (float
    only).
    """
    params = (params or UnicycleParams()).validate()
    limit = params.wheel_speed_limit
    builder = DiagramBuilder()
    to_wheels = builder.AddNamedSystem(
        "command_to_wheel_speeds",
        MatrixGain(params.command_to_wheel_speeds()))
    saturation = builder.AddNamedSystem(
        "wheel_speed_saturation",
        Saturation(np.full(2, -limit), np.full(2, limit)))
    low_pass = builder.AddNamedSystem(
        "wheel_low_pass",
        FirstOrderLowPassFilter(params.filter_time_constant, 2))
    plant = builder.AddNamedSystem("plant",
                                   UnicyclePlant(params, initial_state))
    builder.Connect(to_wheels.get_output_port(), saturation.get_input_port())
    wheels = saturation.get_output_port()
    if wheel_limit is not None:
        from bearing_formation.systems.faults import WheelLimit
        fault = builder.AddNamedSystem("wheel_limit", WheelLimit(*wheel_limit))
        builder.Connect(wheels, fault.get_input_port())
        wheels = fault.get_output_port()
    builder.Connect(wheels, low_pass.get_input_port())
    builder.Connect(low_pass.get_output_port(), plant.get_input_port())
    builder.ExportInput(to_wheels.get_input_port(), "command")
    # The pose [x, y, 0, theta] as a C++ selection of the state (the
    # plant's `pose` port, a Python callback, costs microseconds a step).
    select = np.zeros((4, UNICYCLE_STATE_SIZE))
    select[0, 0] = select[1, 1] = select[3, 2] = 1.0
    pose = builder.AddNamedSystem("pose_selector", MatrixGain(select))
    builder.Connect(plant.GetOutputPort("state"), pose.get_input_port())
    builder.ExportOutput(plant.GetOutputPort("state"), "state")
    builder.ExportOutput(pose.get_output_port(), "pose")
    builder.ExportOutput(plant.GetOutputPort("velocity"), "velocity")
    builder.ExportOutput(low_pass.get_output_port(), "wheel_speeds")
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram
