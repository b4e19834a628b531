"""Reference-tracking controllers: the unicycle tracking law (Eq. 2.16-2.20)
and the quadrotor's cascaded PID (Eq. 2.27-2.29)."""

import dataclasses
import math

import numpy as np
from numba import njit
from pydrake.systems.controllers import PidController
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Multiplexer

from bearing_formation.systems.checks import require_positive, require_nonnegative
from bearing_formation.systems.quadrotor import (
    POSITION,
    QUADROTOR_STATE_SIZE,
    VELOCITY,
    QuadrotorParams,
    euler_rates_of_floats,
)


def wrap_angle(angle):
    """Maps an angle (or array of angles) to (-pi, pi]."""
    if isinstance(angle, float):  # float % is np.mod's floor modulo
        return math.pi - (math.pi - angle) % (2.0 * math.pi)
    return np.pi - np.mod(np.pi - np.asarray(angle), 2.0 * np.pi)


@dataclasses.dataclass(frozen=True)
class UnicycleTrackingGains:
    """k1, k2, k3 of Eq. 2.20 (ours; the thesis does not give them)."""

    k1: float = 3.0
    k2: float = 60.0
    k3: float = 4.0

    def validate(self):
        for field in dataclasses.fields(self):
            require_positive(field.name, getattr(self, field.name))
        return self


class UnicycleTrackingController(LeafSystem):
    """Trajectory-tracking law for a unicycle (Eq. 2.16-2.20, 2.23).

    .. pydrake_system::

        name: UnicycleTrackingController
        input_ports:
        - state
        - reference_pose
        - reference_speed_commands
        output_ports:
        - command

    ``state = [x, y, theta]``; ``reference_pose = [x_d, y_d, z_d, theta_d]``;
    ``reference_speed_commands = [v_d, w_d]``. The body-frame error
    e_B = Rz(theta)^T [x_d - x, y_d - y, theta_d - theta] drives
    u1 = -k1 e1, u2 = -k2 e2 - k3 e3, and the output ``command = [v, w]`` is
    v = v_d cos(e3) - u1, w = w_d - u2. The heading error is wrapped to
    (-pi, pi]. Stateless, direct feedthrough from every input.
    """

    def __init__(self, gains=None):
        super().__init__()
        self.gains = (gains or UnicycleTrackingGains()).validate()
        # Ports kept: get_input_port costs 2 us.
        self._inputs = (self.DeclareVectorInputPort("state", 3),
                        self.DeclareVectorInputPort("reference_pose", 4),
                        self.DeclareVectorInputPort(
                            "reference_speed_commands", 2))
        self.DeclareVectorOutputPort(
            "command", 2, self._calc_command,
            prerequisites_of_calc={self.all_input_ports_ticket()})

    def body_frame_error(self, state, reference_pose):
        x, y, theta = state
        ex, ey = reference_pose[0] - x, reference_pose[1] - y
        c, s = math.cos(theta), math.sin(theta)
        return (c * ex + s * ey, -s * ex + c * ey,
                wrap_angle(float(reference_pose[3] - theta)))

    def _calc_command(self, context, output):
        state, pose, speeds = (port.Eval(context).tolist()
                               for port in self._inputs)
        e1, e2, e3 = self.body_frame_error(state, pose)
        v_d, w_d = speeds
        g = self.gains
        u1 = -g.k1 * e1
        u2 = -g.k2 * e2 - g.k3 * e3
        output.SetFromVector([v_d * math.cos(e3) - u1, w_d - u2])


@dataclasses.dataclass(frozen=True)
class QuadrotorTrackingGains:
    """Gains of the cascaded quadrotor controller (ours; the thesis gives
    none). Position gains act on accelerations [1/s^2, 1/s, 1/s^3];
    attitude gains are scaled by the inertia (natural frequency form)."""

    position_kp: tuple = (6.75, 6.75, 6.75)  # (s + 1.5)^3
    position_kd: tuple = (4.5, 4.5, 4.5)
    position_ki: tuple = (3.375, 3.375, 3.375)
    attitude_kp: tuple = (150.0, 150.0, 60.0)
    attitude_kd: tuple = (22.0, 22.0, 14.0)
    max_tilt: float = 0.6  # roll/pitch set-point limit [rad]

    def validate(self):
        for name in ("position_kp", "position_kd", "attitude_kp",
                     "attitude_kd", "max_tilt"):
            require_positive(name, getattr(self, name))
        require_nonnegative("position_ki", self.position_ki)
        return self


class QuadrotorAttitudeThrustController(LeafSystem):
    """Inner loop of the cascade: a desired acceleration becomes roll/pitch
    set-points, then thrust and torques (Eq. 2.27-2.29).

    .. pydrake_system::

        name: QuadrotorAttitudeThrustController
        input_ports:
        - state
        - acceleration_command
        - feedforward_acceleration
        output_ports:
        - wrench

    With a = feedforward + command and desired yaw psi_d::

        phi_d   = (sin psi_d a_x - cos psi_d a_y) / g          (Eq. 2.27)
        theta_d = (cos psi_d a_x + sin psi_d a_y) / g          (Eq. 2.28)
        T       = m (g + a_z) / (cos phi cos theta)            (gravity + tilt)
        tau     = J (Kp (rpy_d - rpy) - Kd rpy')               (attitude PD)

    ``wrench = [tau_x, tau_y, tau_z, T]``. The roll/pitch set-points are
    clipped to +-max_tilt, and the tilt compensation saturates there too
    (cos phi cos theta no lower than cos(max_tilt); T >= 0). Stateless.
    """

    def __init__(self, params=None, gains=None, desired_yaw=0.0):
        super().__init__()
        self.params = (params or QuadrotorParams()).validate()
        self.gains = (gains or QuadrotorTrackingGains()).validate()
        self.desired_yaw = float(desired_yaw)
        # Ports kept: get_input_port costs 2 us.
        self._inputs = (
            self.DeclareVectorInputPort("state", QUADROTOR_STATE_SIZE),
            self.DeclareVectorInputPort("acceleration_command", 3),
            self.DeclareVectorInputPort("feedforward_acceleration", 3))
        # Its inputs only, not time (the default's all sources).
        self.DeclareVectorOutputPort(
            "wrench", 4, self._calc_wrench,
            prerequisites_of_calc={self.all_input_ports_ticket()})
        # The law is compiled (`attitude_thrust`): Python scalars cost more
        # than the three input evaluations.
        g = self.gains
        self._constants = np.concatenate([
            [self.params.mass, self.params.gravity, self.desired_yaw,
             g.max_tilt], np.asarray(self.params.inertia, dtype=float),
            np.asarray(g.attitude_kp, dtype=float),
            np.asarray(g.attitude_kd, dtype=float)])

    def _calc_wrench(self, context, output):
        state, command, feedforward = self._inputs
        output.SetFromVector(attitude_thrust(
            state.Eval(context), command.Eval(context),
            feedforward.Eval(context), self._constants))


_euler_rates = njit(cache=True, inline="always")(euler_rates_of_floats)


@njit(cache=True)
def attitude_thrust(x, command, feedforward, constants):
    """`QuadrotorAttitudeThrustController`'s law, compiled: the wrench
    [tau, T] from the 12-state `x` and the accelerations; `constants` =
    [m, g, psi_d, max_tilt, J (3), Kp (3), Kd (3)]."""
    mass, g, psi_d, tilt = constants[0], constants[1], constants[2], \
        constants[3]
    ax = command[0] + feedforward[0]
    ay = command[1] + feedforward[1]
    az = command[2] + feedforward[2]
    s, c = math.sin(psi_d), math.cos(psi_d)
    roll_d = min(max((s * ax - c * ay) / g, -tilt), tilt)
    pitch_d = min(max((c * ax + s * ay) / g, -tilt), tilt)
    roll, pitch, yaw = x[3], x[4], x[5]
    rates = _euler_rates(roll, pitch, x[9], x[10], x[11])
    # `wrap_angle`
    yaw_error = math.pi - (math.pi - (psi_d - yaw)) % (2.0 * math.pi)
    errors = (roll_d - roll, pitch_d - pitch, yaw_error)
    wrench = np.empty(4)
    for i in range(3):
        wrench[i] = constants[4 + i] * (constants[7 + i] * errors[i]
                                        - constants[10 + i] * rates[i])
    # Tilt compensation saturated at max_tilt: never 1/0 near the Euler
    # singularity, never negative.
    level = max(math.cos(roll) * math.cos(pitch), math.cos(tilt))
    wrench[3] = max(0.0, mass * (g + az) / level)
    return wrench


def position_velocity_selection():
    """The 6 x 12 matrix picking [p, v] out of the quadrotor state."""
    select = np.zeros((6, QUADROTOR_STATE_SIZE))
    select[0:3, POSITION] = np.eye(3)
    select[3:6, VELOCITY] = np.eye(3)
    return select


def make_quadrotor_tracking_controller(params=None, gains=None,
                                       desired_yaw=0.0):
    """The thesis' cascaded quadrotor controller as one Diagram.

    .. pydrake_system::

        name: quadrotor_tracking_controller
        input_ports:
        - state
        - reference_position
        - reference_velocity
        - reference_acceleration
        output_ports:
        - wrench

    Outer loop: Drake's ``PidController`` on position (desired state
    [p_ref, v_ref]; its state projection picks [p, v] out of the 12-state)
    gives an acceleration command; the reference acceleration is the
    feed-forward. Inner loop: `QuadrotorAttitudeThrustController`.
    """
    gains = (gains or QuadrotorTrackingGains()).validate()
    builder = DiagramBuilder()
    desired = builder.AddNamedSystem("desired_state", Multiplexer([3, 3]))
    # The projection inside the PID instead of a MatrixGain before it: one
    # system fewer to evaluate at every integrator stage, the same
    # products.
    pid = builder.AddNamedSystem(
        "position_pid",
        PidController(position_velocity_selection(),
                      np.asarray(gains.position_kp, dtype=float),
                      np.asarray(gains.position_ki, dtype=float),
                      np.asarray(gains.position_kd, dtype=float)))
    inner = builder.AddNamedSystem(
        "attitude_thrust",
        QuadrotorAttitudeThrustController(params, gains, desired_yaw))
    builder.Connect(desired.get_output_port(),
                    pid.get_input_port_desired_state())
    builder.Connect(pid.get_output_port_control(),
                    inner.GetInputPort("acceleration_command"))
    state_in = builder.ExportInput(pid.get_input_port_estimated_state(),
                                   "state")
    builder.ConnectInput(state_in, inner.GetInputPort("state"))
    builder.ExportInput(desired.get_input_port(0), "reference_position")
    builder.ExportInput(desired.get_input_port(1), "reference_velocity")
    builder.ExportInput(inner.GetInputPort("feedforward_acceleration"),
                        "reference_acceleration")
    builder.ExportOutput(inner.get_output_port(), "wrench")
    diagram = builder.Build()
    diagram.set_name("quadrotor_tracking_controller")
    return diagram
