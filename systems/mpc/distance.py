"""Where a follower MPC's distance d to its leader comes from (SPEC 4.3):
the ground truth (`RelativeDistance`, as the thesis did), a fixed nominal
value (a `ConstantVectorSource`), or `DistanceEstimator`, which uses only
the bearing, the follower's own velocity and heading and the leader's
communicated velocity."""

import math

import numpy as np
from pydrake.systems.framework import LeafSystem

from bearing_formation.systems.bearing import S_Z, projection, rotation_z
from bearing_formation.systems.checks import require_positive


class RelativeDistance(LeafSystem):
    """Ground-truth distance between two agents (the `true` mode).

    .. pydrake_system::

        name: RelativeDistance
        input_ports:
        - pose_a
        - pose_b
        output_ports:
        - distance

    The only place where a follower MPC can see a distance it did not
    estimate; built only in the `true` mode.
    """

    def __init__(self):
        super().__init__()
        # Ports kept (a lookup costs a microsecond); scalars through math.
        self._poses = (self.DeclareVectorInputPort("pose_a", 4),
                       self.DeclareVectorInputPort("pose_b", 4))
        # Inputs only (not time, the default): Drake need not notify it
        # at every integrator stage.
        self.DeclareVectorOutputPort(
            "distance", 1, self._calc,
            prerequisites_of_calc={self.all_input_ports_ticket()})

    def _calc(self, context, output):
        ax, ay, az, _ = self._poses[0].Eval(context).tolist()
        bx, by, bz, _ = self._poses[1].Eval(context).tolist()
        dx, dy, dz = bx - ax, by - ay, bz - az
        output.SetAtIndex(0, math.sqrt(dx * dx + dy * dy + dz * dz))


class DistanceEstimator(LeafSystem):
    """Adaptive observer of the inverse distance rho = 1/d from bearings.

    .. pydrake_system::

        name: DistanceEstimator
        input_ports:
        - bearing
        - follower_velocity
        - follower_heading
        - leader_velocity
        output_ports:
        - distance

    With phi = P(g) Rz(psi)^T (v_l - v_f), the bearing obeys
    g' = rho phi - psi' S g (SPEC 1), linear in rho. The observer runs a
    copy of it and corrects rho with the prediction error, normalised by
    the excitation::

        g_hat'   = rho_hat phi - psi' S g + k_g (g - g_hat)
        rho_hat' = -rho_hat^2 g^T Rz^T (v_l - v_f)
                   + gamma phi^T (g - g_hat) / (eps + |phi|^2)

    (the first term of rho_hat' is the known rate d(1/d)/dt). It converges
    when the relative velocity has a component across the bearing, and
    holds its value when it has none. Discrete, Euler at ``period``.
    ``follower_velocity = [v (3), heading rate]`` (a plant's ``velocity``
    port); ``leader_velocity`` has at least 3 entries (world frame).
    Output: d_hat = 1/rho_hat within [min_distance, max_distance].
    """

    def __init__(self, period=0.001, initial_distance=1.0, bearing_gain=20.0,
                 adaptation_gain=5.0, excitation_floor=1e-4,
                 min_distance=0.05, max_distance=50.0, leader_size=3):
        super().__init__()
        for name, value in (("period", period),
                            ("initial_distance", initial_distance),
                            ("bearing_gain", bearing_gain),
                            ("adaptation_gain", adaptation_gain),
                            ("excitation_floor", excitation_floor),
                            ("min_distance", min_distance)):
            require_positive(name, value)
        if not max_distance > min_distance:
            raise ValueError(f"max_distance {max_distance!r} must exceed "
                             f"min_distance {min_distance!r}")
        self.period = period
        self.initial_distance = initial_distance
        self.k_g, self.gamma = bearing_gain, adaptation_gain
        self.eps = excitation_floor
        self.bounds = (min_distance, max_distance)
        # Ports kept (get_input_port costs 2 us): read every period.
        self._inputs = (
            self.DeclareVectorInputPort("bearing", 3),
            self.DeclareVectorInputPort("follower_velocity", 4),
            self.DeclareVectorInputPort("follower_heading", 1),
            self.DeclareVectorInputPort("leader_velocity", leader_size))
        # State: [initialised, g_hat (3), rho_hat].
        self._state = self.DeclareDiscreteState(
            np.array([0.0, 0.0, 0.0, 0.0, 1.0 / initial_distance]))
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort(
            "distance", 1, self._calc_distance,
            prerequisites_of_calc={self.xd_ticket()})

    def step(self, state, g, follower_velocity, heading, leader_velocity):
        """One Euler step of the observer; returns the new state."""
        initialised, g_hat, rho = state[0], state[1:4], state[4]
        if initialised == 0.0:
            g_hat = g.copy()
        R_T = rotation_z(heading).T
        relative = R_T @ (leader_velocity[:3] - follower_velocity[:3])
        phi = projection(g) @ relative
        error = g - g_hat
        g_hat_dot = rho * phi - follower_velocity[3] * (S_Z @ g) \
            + self.k_g * error
        rho_dot = -rho**2 * (g @ relative) \
            + self.gamma * (phi @ error) / (self.eps + phi @ phi)
        h = self.period
        lo, hi = self.bounds
        rho = np.clip(rho + h * rho_dot, 1.0 / hi, 1.0 / lo)
        return np.concatenate([[1.0], g_hat + h * g_hat_dot, [rho]])

    def _update(self, context, discrete_state):
        state = context.get_discrete_state(self._state).get_value()
        inputs = [port.Eval(context) for port in self._inputs]
        discrete_state.set_value(self._state, self.step(
            state, inputs[0], inputs[1], inputs[2][0], inputs[3]))

    def _calc_distance(self, context, output):
        rho = context.get_discrete_state(self._state).get_value()[4]
        output.SetFromVector([1.0 / rho])
