"""Quadrotor follower MPC (Sec. 5.1, SPEC 4.1): keep the bearing to the
leader at g* while matching the leader's velocities, attitude and
actuation, from bearings and communicated leader signals only."""

import numpy as np

from systems.bearing import normalized_desired_bearing, rotation_z
from systems.mpc.follower import FollowerMpc, diagonal_weights
from systems.quadrotor import QuadrotorParams
from systems.tracking import wrap_angle

# Prediction state x = [g (3), v (3), w (3), rpy (3)]; input u = [tau, T].
G, V, W, RPY = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)

# The leader message: what the leader communicates to a quadrotor follower.
MESSAGE_SIZE = 13  # v (3), w (3), rpy (3), [tau_x, tau_y, tau_z, T]

THESIS_WEIGHTS = {
    "C": [1050.0] * 3,  # bearing
    "D": [16500.0, 16500.0, 30500.0, 700.0, 700.0, 18250.0],  # v, w
    "E": [700.0, 700.0, 18250.0],  # rpy
    "F": [50.0] * 4,  # actuation
    "G": [1050.0] * 3,  # terminal bearing
    "H": [16500.0, 16500.0, 21500.0, 700.0, 700.0, 18250.0],
    "I": [700.0, 700.0, 18250.0],
}

# Ours (README, "MPC tuning"): the thesis weights velocity matching far
# above the bearing, which converges too slowly (bearing error 0.23 at
# 20 s); a terminal bearing weight G of 7e4 meets the targets with the true
# and the estimated distance, while 4e5 makes the follower oscillate.
TUNED_WEIGHTS = dict(THESIS_WEIGHTS, G=[7.0e4] * 3)


class QuadrotorFollowerModel:
    """Prediction model: bearing rate (SPEC 1) + quadrotor dynamics.

    Parameters per stage: ``leader_velocity`` (3, world) and ``distance``
    (1), held over the horizon::

        g'   = P Rz(psi)^T (v_l - v) / d - psi' S g
        v'   = R(rpy) e_z T / m - g e_z
        w'   = J^-1 (tau - w x J w)
        rpy' = E(rpy)^-1 w
    """

    nx, nu = 12, 4
    nr, nr_terminal = 16, 12

    def __init__(self, params=None, max_torque=1.0, min_thrust=6.0,
                 max_thrust=35.0):
        self.params = (params or QuadrotorParams()).validate()
        self.J = np.asarray(self.params.inertia, dtype=float)
        top = min(max_thrust, self.params.max_total_thrust)
        if not min_thrust < top:
            raise ValueError(f"min_thrust {min_thrust!r} must be below the "
                             f"largest thrust {top!r}")
        self.input_matrix = np.eye(4)
        self.input_lower = np.array([-max_torque] * 3 + [min_thrust])
        self.input_upper = np.array([max_torque] * 3 + [top])
        A = np.zeros((12, 12), dtype=bool)
        A[G, :] = True
        A[G, W.start] = False  # psi' depends on w_y, w_z only
        A[V, RPY] = True
        A[W, W] = True
        A[RPY, W] = True
        A[RPY, RPY.start:RPY.start + 2] = True
        self.A_pattern = A
        B = np.zeros((12, 4), dtype=bool)
        B[V, 3] = True
        B[W, 0:3] = np.eye(3, dtype=bool)
        self.B_pattern = B
        self.residual_x_pattern = np.zeros((16, 12), dtype=bool)
        self.residual_x_pattern[:12, :] = np.eye(12, dtype=bool)
        self.residual_u_pattern = np.zeros((16, 4), dtype=bool)
        self.residual_u_pattern[12:, :] = np.eye(4, dtype=bool)
        self.terminal_x_pattern = np.eye(12, dtype=bool)

    def _common(self, x, p):
        """Trigonometry and relative quantities both functions need."""
        M = x.shape[0]
        g, v, w, rpy = x[:, G], x[:, V], x[:, W], x[:, RPY]
        c = dict(g=g, w=w, M=M)
        c["sr"], c["cr"] = np.sin(rpy[:, 0]), np.cos(rpy[:, 0])
        c["sp"], c["cp"] = np.sin(rpy[:, 1]), np.cos(rpy[:, 1])
        c["sy"], c["cy"] = np.sin(rpy[:, 2]), np.cos(rpy[:, 2])
        c["tp"] = c["sp"] / c["cp"]
        dv = p["leader_velocity"] - v
        d = np.broadcast_to(p["distance"][:, 0], (M,))
        cy, sy = c["cy"], c["sy"]
        c["d"] = d
        c["a"] = np.stack([(cy * dv[:, 0] + sy * dv[:, 1]) / d,
                           (-sy * dv[:, 0] + cy * dv[:, 1]) / d,
                           dv[:, 2] / d], axis=1)
        c["yaw_rate"] = (c["sr"] * w[:, 1] + c["cr"] * w[:, 2]) / c["cp"]
        c["ga"] = np.sum(g * c["a"], axis=1)
        c["Sg"] = np.stack([-g[:, 1], g[:, 0], np.zeros(M)], axis=1)
        return c

    def dynamics(self, x, u, p):
        c = self._common(x, p)
        g, w, a, ga, Sg = c["g"], c["w"], c["a"], c["ga"], c["Sg"]
        sr, cr, sp, cp, sy, cy, tp = (c[k] for k in (
            "sr", "cr", "sp", "cp", "sy", "cy", "tp"))
        yaw_rate = c["yaw_rate"]
        wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
        g_dot = a - g * ga[:, None] - yaw_rate[:, None] * Sg
        thrust = u[:, 3] / self.params.mass
        b = np.stack([cr * sp * cy + sr * sy, cr * sp * sy - sr * cy,
                      cr * cp], axis=1)
        v_dot = b * thrust[:, None]
        v_dot[:, 2] -= self.params.gravity
        J = self.J
        w_dot = np.stack([
            (u[:, 0] - (J[2] - J[1]) * wy * wz) / J[0],
            (u[:, 1] - (J[0] - J[2]) * wz * wx) / J[1],
            (u[:, 2] - (J[1] - J[0]) * wx * wy) / J[2]], axis=1)
        rpy_dot = np.stack([wx + sr * tp * wy + cr * tp * wz,
                            cr * wy - sr * wz, yaw_rate], axis=1)
        return np.concatenate([g_dot, v_dot, w_dot, rpy_dot], axis=1)

    def dynamics_jacobians(self, x, u, p):
        c = self._common(x, p)
        M, g, w, a, ga, Sg, d = (c[k] for k in (
            "M", "g", "w", "a", "ga", "Sg", "d"))
        sr, cr, sp, cp, sy, cy, tp = (c[k] for k in (
            "sr", "cr", "sp", "cp", "sy", "cy", "tp"))
        yaw_rate = c["yaw_rate"]
        wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
        zero = np.zeros(M)
        eye3 = np.eye(3)[None]
        S = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        P = eye3 - g[:, :, None] * g[:, None, :]
        A = np.zeros((M, 12, 12))
        B = np.zeros((M, 12, 4))
        # Bearing rows.
        A[:, G, G] = -ga[:, None, None] * eye3 - g[:, :, None] * a[:, None, :] \
            - yaw_rate[:, None, None] * S[None]
        R_T = np.zeros((M, 3, 3))
        R_T[:, 0, 0], R_T[:, 0, 1] = cy, sy
        R_T[:, 1, 0], R_T[:, 1, 1] = -sy, cy
        R_T[:, 2, 2] = 1.0
        A[:, G, V] = -(P @ R_T) / d[:, None, None]
        dyaw_dw = np.stack([zero, sr / cp, cr / cp], axis=1)
        dyaw_droll = (cr * wy - sr * wz) / cp
        dyaw_dpitch = yaw_rate * tp
        A[:, G, W] = -Sg[:, :, None] * dyaw_dw[:, None, :]
        da_dyaw = np.stack([a[:, 1], -a[:, 0], zero], axis=1)
        A[:, G, RPY.start] = -Sg * dyaw_droll[:, None]
        A[:, G, RPY.start + 1] = -Sg * dyaw_dpitch[:, None]
        A[:, G, RPY.start + 2] = np.einsum("kij,kj->ki", P, da_dyaw)
        # Translational rows.
        thrust = u[:, 3] / self.params.mass
        db_droll = np.stack([-sr * sp * cy + cr * sy, -sr * sp * sy - cr * cy,
                             -sr * cp], axis=1)
        db_dpitch = np.stack([cr * cp * cy, cr * cp * sy, -cr * sp], axis=1)
        db_dyaw = np.stack([-cr * sp * sy + sr * cy, cr * sp * cy + sr * sy,
                            zero], axis=1)
        A[:, V, RPY.start] = db_droll * thrust[:, None]
        A[:, V, RPY.start + 1] = db_dpitch * thrust[:, None]
        A[:, V, RPY.start + 2] = db_dyaw * thrust[:, None]
        B[:, V, 3] = np.stack([cr * sp * cy + sr * sy, cr * sp * sy - sr * cy,
                               cr * cp], axis=1) / self.params.mass
        # Rotational rows.
        J = self.J
        A[:, W.start, W.start + 1] = -(J[2] - J[1]) * wz / J[0]
        A[:, W.start, W.start + 2] = -(J[2] - J[1]) * wy / J[0]
        A[:, W.start + 1, W.start] = -(J[0] - J[2]) * wz / J[1]
        A[:, W.start + 1, W.start + 2] = -(J[0] - J[2]) * wx / J[1]
        A[:, W.start + 2, W.start] = -(J[1] - J[0]) * wy / J[2]
        A[:, W.start + 2, W.start + 1] = -(J[1] - J[0]) * wx / J[2]
        B[:, W, 0:3] = np.diag(1.0 / J)[None]
        # Euler-rate rows.
        r0, r1, r2 = RPY.start, RPY.start + 1, RPY.start + 2
        A[:, r0, r0] = cr * tp * wy - sr * tp * wz
        A[:, r0, r1] = (sr * wy + cr * wz) / cp**2
        A[:, r0, W] = np.stack([np.ones(M), sr * tp, cr * tp], axis=1)
        A[:, r1, r0] = -sr * wy - cr * wz
        A[:, r1, W] = np.stack([zero, cr, -sr], axis=1)
        A[:, r2, r0] = dyaw_droll
        A[:, r2, r1] = dyaw_dpitch
        A[:, r2, W] = dyaw_dw
        return A, B

    def stage_residuals(self, x, u, ref):
        """r = [g* - g, v_ref - v, w_l - w, rpy_l - rpy, act_l - u]."""
        M = x.shape[0]
        target = np.concatenate([ref["bearing"], ref["velocity_reference"],
                                 ref["leader_rates"], ref["leader_rpy"]],
                                axis=1)
        r_x = target - x
        r_x[:, RPY] = wrap_angle(r_x[:, RPY])
        r = np.concatenate([r_x, ref["leader_actuation"] - u], axis=1)
        Jx = np.zeros((M, 16, 12))
        Jx[:, :12, :] = -np.eye(12)[None]
        Ju = np.zeros((M, 16, 4))
        Ju[:, 12:, :] = -np.eye(4)[None]
        return r, Jx, Ju

    def terminal_residuals(self, x, ref):
        target = np.concatenate([ref["bearing"][0],
                                 ref["velocity_reference"][0],
                                 ref["leader_rates"][0], ref["leader_rpy"][0]])
        r = target - x
        r[RPY] = wrap_angle(r[RPY])
        return r, -np.eye(12)


class QuadrotorFollowerMpc(FollowerMpc):
    """Bearing-only follower MPC for a quadrotor (SPEC 4.1). Float only.

    .. pydrake_system::

        name: QuadrotorFollowerMpc
        input_ports:
        - follower_state
        - bearing
        - leader_message
        - distance
        output_ports:
        - command

    ``follower_state`` is the follower's own 12-state (only rpy, v and w are
    used); ``bearing`` the measured g to the leader in the follower's yaw
    frame; ``leader_message = [v (3), w (3), rpy (3), tau (3), T]``;
    ``distance`` the value of d the prediction uses (true, nominal or
    estimated). ``command = [tau_x, tau_y, tau_z, T]`` (feeds the wrench
    mapper). The cost is Eq. 5.35 with the weights C..I; leader quantities
    and d are held over the horizon.
    """

    def __init__(self, desired_bearing=(0.6, 0.6, 0.52915), horizon=80,
                 period=0.001, weights=None, solver="auto", params=None,
                 bearing_velocity_gain=0.0,
                 stage_scale=1.0, jacobian_interval=1):
        self.weights = diagonal_weights(TUNED_WEIGHTS, weights,
                                        "quadrotor follower")
        w = self.weights
        model = QuadrotorFollowerModel(params)
        super().__init__(
            model, horizon, period,
            np.concatenate([w["C"], w["D"], w["E"], w["F"]]),
            np.concatenate([w["G"], w["H"], w["I"]]), solver, stage_scale,
            jacobian_interval)
        self.desired_bearing = normalized_desired_bearing(desired_bearing)
        self.set_bearing_velocity_gain(bearing_velocity_gain)
        self.DeclareVectorInputPort("follower_state", 12)
        self.DeclareVectorInputPort("bearing", 3)
        self.DeclareVectorInputPort("leader_message", MESSAGE_SIZE)
        self.DeclareVectorInputPort("distance", 1)
        self.declare_command_output()

    def problem(self, state, bearing, message, distance):
        """(x0, params, reference) from the input values."""
        self.check_distance(distance)
        x0 = np.concatenate([bearing, state[6:9], state[9:12], state[3:6]])
        params = {"leader_velocity": message[None, 0:3],
                  "distance": np.array([[distance]])}
        # The velocity to match: the leader's plus the bearing-only law of
        # Eq. 4.24, k d (g - g*) in the world frame (zero at g = g*).
        correction = self.bearing_velocity_gain * distance * (
            rotation_z(state[5]) @ (bearing - self.desired_bearing))
        reference = {"bearing": self.desired_bearing[None],
                     "velocity_reference": (message[0:3] + correction)[None],
                     "leader_rates": message[None, 3:6],
                     "leader_rpy": message[None, 6:9],
                     "leader_actuation": message[None, 9:13]}
        return x0, params, reference

    def read_problem(self, context):
        return self.problem(*(self.get_input_port(i).Eval(context)
                              for i in range(3)),
                            float(self.get_input_port(3).Eval(context)[0]))

    def initial_input(self, reference):
        return reference["leader_actuation"][0]
