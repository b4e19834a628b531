"""Quadrotor UAV: Newton-Euler plant with rotor speeds squared as input, and
the wrench mapper of Table 2.2 (Sec. 2.1.5, Eq. 2.24-2.26)."""

import dataclasses
import math

import numpy as np
from numba import njit
from pydrake.math import RollPitchYaw_
from pydrake.systems.framework import (
    ContinuousStateIndex,
    DiagramBuilder,
    LeafSystem_,
)
from pydrake.systems.primitives import MatrixGain, Saturation
from pydrake.systems.scalar_conversion import TemplateSystem

from bearing_formation.systems.checks import (
    initial_state_vector,
    require_positive,
    require_shape,
)

QUADROTOR_STATE_SIZE = 12  # p (3), rpy (3), v world (3), w body (3)

# Slices into the quadrotor state.
POSITION = slice(0, 3)
RPY = slice(3, 6)
VELOCITY = slice(6, 9)
BODY_RATES = slice(9, 12)


@dataclasses.dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters of the quadrotor (Table 2.2 defaults)."""

    mass: float = 1.5  # [kg]
    inertia: tuple = (0.029125, 0.029125, 0.055225)  # diag J [kg m^2]
    # Rotor centres (x, y) in the body frame [m].
    rotor_positions: tuple = ((0.13, -0.22), (-0.13, 0.20), (0.13, 0.22),
                              (-0.13, -0.20))
    thrust_coefficient: float = 5.84e-6  # c_f [N s^2]
    drag_thrust_ratio: float = 0.06  # c_tau [m]
    spin_directions: tuple = (-1.0, -1.0, 1.0, 1.0)
    max_rotor_speed: float = 1100.0  # [rad/s]
    gravity: float = 9.81  # [m/s^2]

    def validate(self):
        for name in ("mass", "inertia", "thrust_coefficient",
                     "drag_thrust_ratio", "max_rotor_speed", "gravity"):
            require_positive(name, getattr(self, name))
        require_shape("inertia", self.inertia, (3,))
        require_shape("rotor_positions", self.rotor_positions, (4, 2))
        spins = require_shape("spin_directions", self.spin_directions, (4,))
        if not np.all(np.isin(spins, (-1.0, 1.0))):
            raise ValueError(
                f"spin_directions must be +1 or -1, got {self.spin_directions!r}")
        if abs(np.linalg.det(self.force_matrix())) < 1e-30:
            raise ValueError(
                "rotor_positions and spin_directions give a singular force "
                f"matrix: {self.rotor_positions!r}, {self.spin_directions!r}")
        return self

    @property
    def inertia_matrix(self):
        return np.diag(np.asarray(self.inertia, dtype=float))

    def force_matrix(self):
        """F with [T, tau_x, tau_y, tau_z] = F u^2 (Eq. 2.26)."""
        positions = np.asarray(self.rotor_positions, dtype=float)
        cf = self.thrust_coefficient
        return np.vstack([
            cf * np.ones(4),
            cf * positions[:, 1],
            -cf * positions[:, 0],
            cf * self.drag_thrust_ratio * np.asarray(self.spin_directions),
        ])

    def wrench_mapper_matrix(self):
        """M with u^2 = M [tau_x, tau_y, tau_z, T] (Table 2.2's mapper)."""
        reorder = np.array([[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0],
                            [0, 0, 1, 0]], dtype=float)
        # F u^2 = [T, tau]; reorder maps [tau, T] -> [T, tau].
        return np.linalg.solve(self.force_matrix(), reorder)

    @property
    def hover_thrust(self):
        return self.mass * self.gravity

    @property
    def max_total_thrust(self):
        return 4.0 * self.thrust_coefficient * self.max_rotor_speed**2


def euler_rates_from_body_rates(rpy, w):
    """rpy' for R = Rz(yaw) Ry(pitch) Rx(roll) and body angular velocity w.

    Works on scalars of any Drake type and on stacked arrays (rpy and w of
    shape (..., 3)); singular at pitch = +-pi/2.
    """
    roll, pitch = rpy[..., 0], rpy[..., 1]
    sr, cr = np.sin(roll), np.cos(roll)
    cp, tp = np.cos(pitch), np.tan(pitch)
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    rates = [wx + sr * tp * wy + cr * tp * wz, cr * wy - sr * wz,
             (sr * wy + cr * wz) / cp]
    if np.ndim(rpy) == 1:  # one attitude (the plant's hot path): no stack
        return np.array(rates)
    return np.stack(rates, axis=-1)


def euler_rates_of_floats(roll, pitch, wx, wy, wz):
    """`euler_rates_from_body_rates` for float scalars, as a tuple (math,
    not numpy: a tenth of the cost on the hot paths)."""
    sr, cr = math.sin(roll), math.cos(roll)
    cp, tp = math.cos(pitch), math.tan(pitch)
    return (wx + sr * tp * wy + cr * tp * wz, cr * wy - sr * wz,
            (sr * wy + cr * wz) / cp)


def pose_from_state(x):
    """The ``pose`` output ``[p, psi]`` of a 12-state (any scalar type)."""
    return np.array([x[0], x[1], x[2], x[5]])


def velocity_from_state(x):
    """The ``velocity`` output ``[v, psi']`` of a 12-state."""
    if x.dtype == float:
        rate = euler_rates_of_floats(*x[3:5].tolist(), *x[9:12].tolist())[2]
    else:
        rate = euler_rates_from_body_rates(x[RPY], x[BODY_RATES])[2]
    return np.array([x[6], x[7], x[8], rate])


def derivative_constants(params):
    """The constants `quadrotor_derivatives` takes: F (16, row-major),
    mass, gravity, diag J (3)."""
    return np.concatenate([params.force_matrix().ravel(),
                           [params.mass, params.gravity],
                           np.asarray(params.inertia, dtype=float)])


@njit(cache=True)
def quadrotor_derivatives(x, u2, force, constants):
    """x' of `QuadrotorPlant` (Eq. 2.25-2.26) for float arrays: state x
    (12), rotor speeds squared u2 (4), world force (3) and
    `derivative_constants`. The compiled twin of the plant's generic path
    (a few microseconds instead of about 60 in numpy)."""
    c = constants
    wrench = np.empty(4)  # [T, tau_x, tau_y, tau_z] = F u^2
    for i in range(4):
        wrench[i] = c[4 * i] * u2[0] + c[4 * i + 1] * u2[1] \
            + c[4 * i + 2] * u2[2] + c[4 * i + 3] * u2[3]
    mass, gravity, jx, jy, jz = c[16], c[17], c[18], c[19], c[20]
    sr, cr = math.sin(x[3]), math.cos(x[3])
    sp, cp = math.sin(x[4]), math.cos(x[4])
    sy, cy = math.sin(x[5]), math.cos(x[5])
    wx, wy, wz = x[9], x[10], x[11]
    tp = sp / cp
    xdot = np.empty(12)
    xdot[0:3] = x[6:9]
    xdot[3] = wx + sr * tp * wy + cr * tp * wz
    xdot[4] = cr * wy - sr * wz
    xdot[5] = (sr * wy + cr * wz) / cp
    # Third column of R = Rz(psi) Ry(theta) Rx(phi), times the thrust.
    thrust = wrench[0]
    xdot[6] = ((cy * sp * cr + sy * sr) * thrust + force[0]) / mass
    xdot[7] = ((sy * sp * cr - cy * sr) * thrust + force[1]) / mass
    xdot[8] = (cp * cr * thrust + force[2]) / mass - gravity
    xdot[9] = (wrench[1] - (jz - jy) * wy * wz) / jx
    xdot[10] = (wrench[2] - (jx - jz) * wz * wx) / jy
    xdot[11] = (wrench[3] - (jy - jx) * wx * wy) / jz
    return xdot


_NO_FORCE = np.zeros(3)


@TemplateSystem.define("QuadrotorPlant_")
def QuadrotorPlant_(T):

    class Impl(LeafSystem_[T]):
        """Newton-Euler quadrotor driven by its rotor speeds squared.

        .. pydrake_system::

            name: QuadrotorPlant
            input_ports:
            - rotor_speeds_squared
            - disturbance_force (optional)
            output_ports:
            - state
            - pose
            - velocity
            - applied_wrench

        State ``[p (3), rpy (3), v (3), w (3)]``: world position, roll-pitch-
        yaw with R = Rz(psi) Ry(theta) Rx(phi) (Eq. 2.24), world velocity,
        body angular velocity. Equations (Eq. 2.25-2.26)::

            [T, tau] = F u^2
            p' = v
            rpy' = E(rpy)^-1 w           (consistent with R)
            m v' = -m g e_z + R [0, 0, T] + f_d
            J w' = -w x J w + tau

        ``disturbance_force`` f_d is a world-frame force, zero when not
        connected. ``pose = [p, psi]``; ``velocity = [v, psi']``;
        ``applied_wrench = [tau_x, tau_y, tau_z, T]`` is what the rotors
        produce (direct feedthrough). Supports double (the compiled
        `quadrotor_derivatives`), AutoDiffXd and Expression (numpy,
        `generic_derivatives`). ``initial_state`` (default zeros) is the state of a new
        context.
        """

        def _construct(self, params=None, initial_state=None,
                       converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.params = (params or QuadrotorParams()).validate()
            self._F = self.params.force_matrix()
            self._J = np.asarray(self.params.inertia, dtype=float)
            self.initial_state = initial_state
            self.DeclareContinuousState(
                initial_state_vector(T, "initial_state", initial_state,
                                     QUADROTOR_STATE_SIZE),
                0, 0, QUADROTOR_STATE_SIZE)
            rotors = self.DeclareVectorInputPort("rotor_speeds_squared", 4)
            self._rotors = rotors  # ports kept: get_input_port costs 2 us
            self._disturbance = self.DeclareVectorInputPort(
                "disturbance_force", 3)
            self._constants = derivative_constants(self.params)
            self.DeclareStateOutputPort("state", ContinuousStateIndex(0))
            self.DeclareVectorOutputPort(
                "pose", 4, self._calc_pose,
                prerequisites_of_calc={self.all_state_ticket()})
            self.DeclareVectorOutputPort(
                "velocity", 4, self._calc_velocity,
                prerequisites_of_calc={self.all_state_ticket()})
            self.DeclareVectorOutputPort(
                "applied_wrench", 4, self._calc_wrench,
                prerequisites_of_calc={
                    self.input_port_ticket(rotors.get_index())})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.params, other.initial_state,
                            converter=converter)

        def _state(self, context):
            return context.get_continuous_state_vector().CopyToVector()

        def _thrust_and_torques(self, context):
            u2 = self._rotors.Eval(context)
            return self._F @ u2  # [T, tau_x, tau_y, tau_z]

        def _force(self, context):
            disturbance = self._disturbance
            if disturbance.HasValue(context):
                return disturbance.Eval(context)
            return _NO_FORCE

        def DoCalcTimeDerivatives(self, context, derivatives):
            if T is float:
                derivatives.SetFromVector(quadrotor_derivatives(
                    self._state(context), self._rotors.Eval(context),
                    self._force(context), self._constants))
            else:
                derivatives.SetFromVector(self.generic_derivatives(context))

        def generic_derivatives(self, context):
            """x' in numpy on any scalar type (the float path calls the
            compiled `quadrotor_derivatives`)."""
            x = self._state(context)
            rpy, v, w = x[RPY], x[VELOCITY], x[BODY_RATES]
            wrench = self._thrust_and_torques(context)
            force = self._force(context)
            params = self.params
            R = RollPitchYaw_[T](rpy).ToRotationMatrix().matrix()
            acceleration = (R[:, 2] * wrench[0] + force) / params.mass \
                - np.array([0.0, 0.0, params.gravity])
            J = self._J
            # w x J w, written out (np.cross costs more than the plant).
            gyroscopic = np.array([(J[2] - J[1]) * w[1] * w[2],
                                   (J[0] - J[2]) * w[2] * w[0],
                                   (J[1] - J[0]) * w[0] * w[1]])
            w_dot = (wrench[1:] - gyroscopic) / J
            rpy_dot = euler_rates_from_body_rates(rpy, w)
            return np.concatenate([v, rpy_dot, acceleration, w_dot])

        def _calc_pose(self, context, output):
            output.SetFromVector(pose_from_state(self._state(context)))

        def _calc_velocity(self, context, output):
            if T is float:  # `velocity_from_state` in scalars
                _, _, _, roll, pitch, _, vx, vy, vz, _, wy, wz = \
                    context.get_continuous_state().CopyToVector().tolist()
                rate = (math.sin(roll) * wy + math.cos(roll) * wz) \
                    / math.cos(pitch)
                output.SetFromVector([vx, vy, vz, rate])
            else:
                output.SetFromVector(velocity_from_state(
                    self._state(context)))

        def _calc_wrench(self, context, output):
            thrust, tau_x, tau_y, tau_z = self._thrust_and_torques(context)
            output.SetFromVector(np.array([tau_x, tau_y, tau_z, thrust]))

    return Impl


QuadrotorPlant = QuadrotorPlant_[None]


def mapper_clips(params, wrench, tolerance=1e-6):
    """Whether the wrench mapper clips a rotor, for wrenches [tau_x, tau_y,
    tau_z, T] (4, n): True where some u_i^2 = (M wrench)_i leaves [0,
    w_max^2] by more than ``tolerance`` w_max^2 (1e-6: 1.2 rad^2/s^2 with
    Table 2.2, below 1e-3 rad/s of rotor speed)."""
    wrench = np.asarray(wrench, dtype=float)
    if wrench.ndim != 2 or wrench.shape[0] != 4:
        raise ValueError(f"wrench must have shape (4, n), got {wrench.shape}")
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be non-negative, got {tolerance!r}")
    square = params.max_rotor_speed**2
    speeds = params.wrench_mapper_matrix() @ wrench
    margin = tolerance * square
    return np.any((speeds < -margin) | (speeds > square + margin), axis=0)


def applied_wrench_matrix(params):
    """[tau_x, tau_y, tau_z, T] = W u^2: the rows of F reordered."""
    return np.roll(params.force_matrix(), -1, axis=0)


def make_wrench_mapper(params=None):
    """Wrench [tau_x, tau_y, tau_z, T] -> clipped rotor speeds squared.

    .. pydrake_system::

        name: wrench_mapper
        input_ports:
        - wrench
        output_ports:
        - rotor_speeds_squared

    A ``MatrixGain`` with Table 2.2's mapper F^-1 followed by a
    ``Saturation`` to [0, max_rotor_speed^2].
    """
    params = (params or QuadrotorParams()).validate()
    builder = DiagramBuilder()
    gain = builder.AddNamedSystem(
        "inverse_force_matrix", MatrixGain(params.wrench_mapper_matrix()))
    clip = builder.AddNamedSystem(
        "rotor_speed_limits",
        Saturation(np.zeros(4), np.full(4, params.max_rotor_speed**2)))
    builder.Connect(gain.get_output_port(), clip.get_input_port())
    builder.ExportInput(gain.get_input_port(), "wrench")
    builder.ExportOutput(clip.get_output_port(), "rotor_speeds_squared")
    diagram = builder.Build()
    diagram.set_name("wrench_mapper")
    return diagram


def make_quadrotor(params=None, name="quadrotor", initial_state=None,
                   rotor_efficiency=()):
    """The quadrotor plant behind its wrench mapper, as one Diagram.

    .. pydrake_system::

        name: quadrotor
        input_ports:
        - wrench
        - disturbance_force (optional)
        output_ports:
        - state
        - pose
        - velocity
        - applied_wrench
        - rotor_speeds_squared

    ``initial_state`` (12, the plant's layout) is the plant's default state.
    ``pose`` is the plant's, selected from ``state`` by a ``MatrixGain``;
    ``applied_wrench`` the plant's too, from the rotor speeds squared that
    reach it by another (`applied_wrench_matrix`).
    ``rotor_efficiency``, a list of (rotor, factor, start), puts a
    `RotorEfficiency` fault between the mapper and the plant (float only;
    ``rotor_speeds_squared`` stays the mapper's command).
    """
    params = (params or QuadrotorParams()).validate()
    builder = DiagramBuilder()
    mapper = builder.AddNamedSystem("wrench_mapper", make_wrench_mapper(params))
    plant = builder.AddNamedSystem("plant",
                                   QuadrotorPlant(params, initial_state))
    rotors = mapper.get_output_port()
    if rotor_efficiency:
        from bearing_formation.systems.faults import RotorEfficiency
        worn = builder.AddNamedSystem("rotor_efficiency",
                                      RotorEfficiency(rotor_efficiency))
        builder.Connect(rotors, worn.get_input_port())
        rotors = worn.get_output_port()
    builder.Connect(rotors, plant.get_input_port(0))
    # What the rotors produce, in C++ (the plant's `applied_wrench`, a
    # Python callback, evaluated once a step for the followers' messages).
    wrench = builder.AddNamedSystem(
        "applied_wrench", MatrixGain(applied_wrench_matrix(params)))
    builder.Connect(rotors, wrench.get_input_port())
    builder.ExportInput(mapper.get_input_port(), "wrench")
    builder.ExportInput(plant.GetInputPort("disturbance_force"),
                        "disturbance_force")
    # The pose as a C++ selection of the state (the plant's `pose` port,
    # a Python callback, costs several microseconds a step).
    select = np.zeros((4, QUADROTOR_STATE_SIZE))
    select[0:3, POSITION] = np.eye(3)
    select[3, 5] = 1.0  # yaw
    pose = builder.AddNamedSystem("pose_selector", MatrixGain(select))
    builder.Connect(plant.GetOutputPort("state"), pose.get_input_port())
    builder.ExportOutput(plant.GetOutputPort("state"), "state")
    builder.ExportOutput(pose.get_output_port(), "pose")
    builder.ExportOutput(plant.GetOutputPort("velocity"), "velocity")
    builder.ExportOutput(wrench.get_output_port(), "applied_wrench")
    builder.ExportOutput(mapper.get_output_port(), "rotor_speeds_squared")
    diagram = builder.Build()
    diagram.set_name(name)
    return diagram
