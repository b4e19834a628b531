"""Bearing-only formation control laws (Ch. 4) and the kinematic agent
models they drive.

Positions enter the controllers only through the bearings they define
(the controllers compute g_ij from the stacked positions, which stands for
each agent's bearing sensor); no distance or position is used otherwise.
"""

import numpy as np
from pydrake.systems.framework import BasicVector_, LeafSystem, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from bearing_formation.systems.bearing import S_Z, projection, rotation_z
from bearing_formation.systems.checks import initial_state_vector
from bearing_formation.systems.rigidity import check_edges

LAWS = ("leaderless", "proportional", "proportional-integral")


class BearingFormationController(LeafSystem):
    """Bearing-only formation laws for a team of single integrators.

    .. pydrake_system::

        name: BearingFormationController
        input_ports:
        - positions
        output_ports:
        - velocities

    ``positions`` stacks the n agents' positions (n d); ``velocities`` the
    velocity commands. Laws, with g_ij the bearing of edge (i, j):

    * ``leaderless`` (Eq. 4.5): p_i' = -sum_j P_gij g*_ij for every agent;
      the edges are undirected (each agent senses each neighbour), which
      keeps the centroid and the scale invariant;
    * ``proportional`` (Eq. 4.24): followers p_i' = sum_j (g_ij - g*_ij);
      leaders move at ``leader_velocity``;
    * ``proportional-integral`` (Eq. 4.26): adds k_I times the integral of
      the same sum (continuous state, one d-vector per follower), for
      leaders at constant velocity.

    ``leader_velocity(t)`` is a function of time returning a d-vector (the
    same for every leader).
    """

    def __init__(self, n, dimension, edges, desired_bearings, law,
                 leaders=(), leader_velocity=None, kp=1.0, ki=0.5):
        super().__init__()
        if law not in LAWS:
            raise ValueError(f"law must be one of {', '.join(LAWS)}; "
                             f"got {law!r}")
        self.n, self.d = n, dimension
        self.edges = check_edges(n, edges)
        g = np.asarray(desired_bearings, dtype=float)
        if g.shape != (len(self.edges), dimension):
            raise ValueError(f"desired_bearings must have shape "
                             f"{(len(self.edges), dimension)}, got {g.shape}")
        self.desired = g / np.linalg.norm(g, axis=1)[:, None]
        self.law = law
        self.leaders = [int(i) for i in leaders]
        if law == "leaderless" and self.leaders:
            raise ValueError("the leaderless law takes no leaders")
        if law != "leaderless" and not self.leaders:
            raise ValueError(f"the {law} law needs at least one leader")
        self.followers = [i for i in range(n) if i not in self.leaders]
        self.leader_velocity = leader_velocity or (
            lambda t: np.zeros(dimension))
        self.kp, self.ki = float(kp), float(ki)
        self.DeclareVectorInputPort("positions", n * dimension)
        if law == "proportional-integral":
            self.DeclareContinuousState(len(self.followers) * dimension)
        self.DeclareVectorOutputPort(
            "velocities", n * dimension, self._calc_velocities,
            prerequisites_of_calc={self.all_sources_ticket()})

    def bearings(self, positions):
        p = positions.reshape(self.n, self.d)
        e = p[self.edges[:, 1]] - p[self.edges[:, 0]]
        lengths = np.linalg.norm(e, axis=1)
        if np.any(lengths < 1e-9):
            k = int(np.argmin(lengths))
            i, j = self.edges[k]
            raise RuntimeError(f"agents {i} and {j} collided: their bearing "
                               "is undefined")
        return e / lengths[:, None]

    def bearing_sums(self, positions):
        """Per agent: sum over its edges of (g_ij - g*_ij) (n, d)."""
        g = self.bearings(positions)
        sums = np.zeros((self.n, self.d))
        np.add.at(sums, self.edges[:, 0], g - self.desired)
        return sums

    def _calc_velocities(self, context, output):
        positions = self.get_input_port(0).Eval(context)
        if self.law == "leaderless":
            g = self.bearings(positions)
            velocity = np.zeros((self.n, self.d))
            for k, (i, j) in enumerate(self.edges):
                # Undirected: i senses j and j senses i.
                velocity[i] -= projection(g[k]) @ self.desired[k]
                velocity[j] -= projection(-g[k]) @ (-self.desired[k])
            output.SetFromVector(velocity.ravel())
            return
        velocity = self.kp * self.bearing_sums(positions)
        if self.law == "proportional-integral":
            integral = context.get_continuous_state_vector().CopyToVector()
            velocity[self.followers] += self.ki * integral.reshape(-1, self.d)
        velocity[self.leaders] = self.leader_velocity(context.get_time())
        output.SetFromVector(velocity.ravel())

    def DoCalcTimeDerivatives(self, context, derivatives):
        if self.law != "proportional-integral":
            return
        positions = self.get_input_port(0).Eval(context)
        sums = self.bearing_sums(positions)[self.followers]
        derivatives.get_mutable_vector().SetFromVector(sums.ravel())


@TemplateSystem.define("YawKinematicsPlant_")
def YawKinematicsPlant_(T):

    class Impl(LeafSystem_[T]):
        """The simplified quadrotor of Eq. 4.6: body-frame velocity and yaw
        rate commands.

        .. pydrake_system::

            name: YawKinematicsPlant
            input_ports:
            - body_velocity_command
            output_ports:
            - pose

        State and ``pose`` ``[p (3), psi]``; input ``[u (3), w]``:
        p' = Rz(psi) u, psi' = w. Supports double, AutoDiffXd, Expression.
        ``initial_state`` (default zeros) is the state of a new context.
        """

        def _construct(self, initial_state=None, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.initial_state = initial_state
            self.DeclareContinuousState(
                initial_state_vector(T, "initial_state", initial_state, 4),
                0, 0, 4)
            self.DeclareVectorInputPort("body_velocity_command", 4)
            self.DeclareVectorOutputPort(
                "pose", BasicVector_[T](4), self._calc_pose,
                prerequisites_of_calc={self.all_state_ticket()})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.initial_state, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            x = context.get_continuous_state_vector().CopyToVector()
            u = self.get_input_port(0).Eval(context)
            p_dot = rotation_z(x[3]) @ u[:3]
            derivatives.get_mutable_vector().SetFromVector(
                np.append(p_dot, u[3]))

        def _calc_pose(self, context, output):
            output.SetFromVector(
                context.get_continuous_state_vector().CopyToVector())

    return Impl


YawKinematicsPlant = YawKinematicsPlant_[None]


class BearingYawFormationController(LeafSystem):
    """Scale-free bearing formation law for agents with a yaw (Eq. 4.13-4.14).

    .. pydrake_system::

        name: BearingYawFormationController
        input_ports:
        - poses
        output_ports:
        - body_velocity_commands

    ``poses`` stacks n ``[p, psi]``; bearings b_ij are measured in agent
    i's yaw frame. Output, per agent ``[u (3), w]`` (Eq. 4.14)::

        u_i = -k_c sum_(i,j) P_ij b*_ij + k_c sum_(j,i) R_ij P_ji b*_ji
        w_i =  k_c sum_(i,j) b_ij^T S b*_ij

    with R_ij = Rz(psi_j - psi_i): only relative quantities (bearings and
    relative yaw) are used.
    """

    def __init__(self, n, edges, desired_bearings, gain=1.0):
        super().__init__()
        self.n = n
        self.edges = check_edges(n, edges)
        g = np.asarray(desired_bearings, dtype=float)
        if g.shape != (len(self.edges), 3):
            raise ValueError(f"desired_bearings must have shape "
                             f"{(len(self.edges), 3)}, got {g.shape}")
        self.desired = g / np.linalg.norm(g, axis=1)[:, None]
        self.gain = float(gain)
        self.DeclareVectorInputPort("poses", 4 * n)
        self.DeclareVectorOutputPort("body_velocity_commands", 4 * n,
                                     self._calc)

    def bearings(self, poses):
        q = poses.reshape(self.n, 4)
        out = []
        for i, j in self.edges:
            e = q[j, :3] - q[i, :3]
            distance = np.linalg.norm(e)
            if distance < 1e-9:
                raise RuntimeError(f"agents {i} and {j} collided: their "
                                   "bearing is undefined")
            out.append(rotation_z(q[i, 3]).T @ e / distance)
        return np.array(out)

    def _calc(self, context, output):
        poses = self.get_input_port(0).Eval(context)
        q = poses.reshape(self.n, 4)
        b = self.bearings(poses)
        command = np.zeros((self.n, 4))
        for k, (i, j) in enumerate(self.edges):
            P = projection(b[k])
            command[i, :3] -= self.gain * P @ self.desired[k]
            command[j, :3] += self.gain * rotation_z(q[i, 3] - q[j, 3]) \
                @ P @ self.desired[k]
            command[i, 3] += self.gain * b[k] @ S_Z @ self.desired[k]
        output.SetFromVector(command.ravel())
