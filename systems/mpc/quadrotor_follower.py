"""Quadrotor follower MPC (Sec. 5.1, SPEC 4.1): keep the bearing to the
leader at g* while matching the leader's velocities, attitude and
actuation, from bearings and communicated leader signals only."""

import numpy as np
from numba import njit

from bearing_formation.systems.bearing import normalized_desired_bearing
from bearing_formation.systems.mpc.clearance import ClearanceRows
from bearing_formation.systems.mpc.follower import FollowerMpc, diagonal_weights
from bearing_formation.systems.mpc.follower_inputs import (
    clearance_arguments,
    disturbance_update,
    fixed_clearance_arguments,
    quadrotor_problem,
)
from bearing_formation.systems.mpc.kernels import (
    plan_states,
    stage,
    stage_arrays,
)
from bearing_formation.systems.mpc.rk4_generated import quadrotor_sensitivity
from bearing_formation.systems.quadrotor import QuadrotorParams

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

# Ours (README, "Quadrotor follower"): the thesis weights velocity matching
# far above the bearing, which converges too slowly (bearing error 0.23 at
# 20 s), and its weight on matching the leader's roll and pitch rates (700)
# leaves the bearing loop a mode at 0.39 Hz damped at zeta = 0.01 (the
# ripple of issue 10): the rates are how the follower tilts to brake. With
# 70 there the mode is gone and a terminal bearing weight G of 2e5 (7e4
# before; 4e5 made the old loop unstable) converges within 20 s with the
# true and the estimated distance.
TUNED_WEIGHTS = dict(
    THESIS_WEIGHTS, D=[16500.0, 16500.0, 30500.0, 70.0, 70.0, 18250.0],
    G=[2.0e5] * 3)
# The tilt limit's soft penalty (issue 16): weight on the roll and pitch
# beyond +-max_tilt, zero inside (not in the thesis).
TUNED_WEIGHTS["T"] = [1.0e6, 1.0e6]

#: Default roll/pitch limit of the follower's plan [rad].
MAX_TILT = 0.6

@njit(cache=True, inline="always")
def _derivatives(x, u, leader_velocity, d, constants, f, A, B, jacobians):
    """f(x, u) of one stage into ``f`` and, with ``jacobians``, the
    structural nonzeros of A = df/dx and B = df/du into ``A``, ``B`` (their
    other entries are left as they are: zero)."""
    mass, gravity, J0, J1, J2 = constants
    g0, g1, g2 = x[0], x[1], x[2]
    wx, wy, wz = x[6], x[7], x[8]
    sr, cr = np.sin(x[9]), np.cos(x[9])
    sp, cp = np.sin(x[10]), np.cos(x[10])
    sy, cy = np.sin(x[11]), np.cos(x[11])
    dv0 = leader_velocity[0] - x[3]
    dv1 = leader_velocity[1] - x[4]
    dv2 = leader_velocity[2] - x[5]
    # a = Rz(psi)^T (v_l - v) / d; psi' = (sr w_y + cr w_z) / cp.
    a0 = (cy * dv0 + sy * dv1) / d
    a1 = (-sy * dv0 + cy * dv1) / d
    a2 = dv2 / d
    yaw_rate = (sr * wy + cr * wz) / cp
    ga = g0 * a0 + g1 * a1 + g2 * a2
    tp = sp / cp
    thrust = u[3] / mass
    # b = R(rpy) e_z.
    b0 = cr * sp * cy + sr * sy
    b1 = cr * sp * sy - sr * cy
    b2 = cr * cp
    f[0] = a0 - g0 * ga + yaw_rate * g1
    f[1] = a1 - g1 * ga - yaw_rate * g0
    f[2] = a2 - g2 * ga
    f[3] = b0 * thrust
    f[4] = b1 * thrust
    f[5] = b2 * thrust - gravity
    f[6] = (u[0] - (J2 - J1) * wy * wz) / J0
    f[7] = (u[1] - (J0 - J2) * wz * wx) / J1
    f[8] = (u[2] - (J1 - J0) * wx * wy) / J2
    f[9] = wx + sr * tp * wy + cr * tp * wz
    f[10] = cr * wy - sr * wz
    f[11] = yaw_rate
    if not jacobians:
        return
    # g' = P Rz^T (v_l - v) / d - psi' S g, P = I - g g^T.
    g = (g0, g1, g2)
    a = (a0, a1, a2)
    Sg = (-g1, g0, 0.0)
    da_dyaw = (a1, -a0, 0.0)
    dyaw_droll = (cr * wy - sr * wz) / cp
    dyaw_dpitch = yaw_rate * tp
    for i in range(3):
        for j in range(3):
            A[i, j] = -g[i] * a[j] - (ga if i == j else 0.0)
        # -P Rz^T / d (Rz^T rows (cy, sy, 0), (-sy, cy, 0), (0, 0, 1)).
        P0 = (1.0 if i == 0 else 0.0) - g[i] * g[0]
        P1 = (1.0 if i == 1 else 0.0) - g[i] * g[1]
        P2 = (1.0 if i == 2 else 0.0) - g[i] * g[2]
        A[i, 3] = -(P0 * cy - P1 * sy) / d
        A[i, 4] = -(P0 * sy + P1 * cy) / d
        A[i, 5] = -P2 / d
        A[i, 7] = -Sg[i] * (sr / cp)
        A[i, 8] = -Sg[i] * (cr / cp)
        A[i, 9] = -Sg[i] * dyaw_droll
        A[i, 10] = -Sg[i] * dyaw_dpitch
        A[i, 11] = P0 * da_dyaw[0] + P1 * da_dyaw[1]
    A[0, 1] += yaw_rate
    A[1, 0] -= yaw_rate
    # v' = R e_z T / m - gravity e_z.
    A[3, 9] = (-sr * sp * cy + cr * sy) * thrust
    A[4, 9] = (-sr * sp * sy - cr * cy) * thrust
    A[5, 9] = -sr * cp * thrust
    A[3, 10] = cr * cp * cy * thrust
    A[4, 10] = cr * cp * sy * thrust
    A[5, 10] = -cr * sp * thrust
    A[3, 11] = (-cr * sp * sy + sr * cy) * thrust
    A[4, 11] = (cr * sp * cy + sr * sy) * thrust
    A[5, 11] = 0.0
    B[3, 3] = b0 / mass
    B[4, 3] = b1 / mass
    B[5, 3] = b2 / mass
    # w' = J^-1 (tau - w x J w).
    A[6, 6] = A[7, 7] = A[8, 8] = 0.0
    A[6, 7] = -(J2 - J1) * wz / J0
    A[6, 8] = -(J2 - J1) * wy / J0
    A[7, 6] = -(J0 - J2) * wz / J1
    A[7, 8] = -(J0 - J2) * wx / J1
    A[8, 6] = -(J1 - J0) * wy / J2
    A[8, 7] = -(J1 - J0) * wx / J2
    B[6, 0] = 1.0 / J0
    B[7, 1] = 1.0 / J1
    B[8, 2] = 1.0 / J2
    # rpy' = E(rpy)^-1 w.
    A[9, 6] = 1.0
    A[9, 7] = sr * tp
    A[9, 8] = cr * tp
    A[9, 9] = cr * tp * wy - sr * tp * wz
    A[9, 10] = (sr * wy + cr * wz) / cp**2
    A[10, 6] = 0.0
    A[10, 7] = cr
    A[10, 8] = -sr
    A[10, 9] = -sr * wy - cr * wz
    A[10, 10] = 0.0
    A[11, 6] = 0.0
    A[11, 7] = sr / cp
    A[11, 8] = cr / cp
    A[11, 9] = dyaw_droll
    A[11, 10] = dyaw_dpitch


@njit(cache=True)
def _dynamics(x, u, leader_velocity, distance, constants):
    """The prediction model's right-hand side, per stage (compiled)."""
    f = np.empty_like(x)
    A, B = np.zeros((12, 12)), np.zeros((12, 4))
    for k in range(x.shape[0]):
        _derivatives(x[k], u[k], stage(leader_velocity, k),
                     stage(distance, k), constants, f[k], A, B, False)
    return f


@njit(cache=True)
def _dynamics_jacobians(x, u, leader_velocity, distance, constants):
    """(A, B) = d f / d(x, u) of `_dynamics`, per stage (compiled)."""
    M = x.shape[0]
    A, B = np.zeros((M, 12, 12)), np.zeros((M, 12, 4))
    f = np.empty(12)
    for k in range(M):
        _derivatives(x[k], u[k], stage(leader_velocity, k),
                     stage(distance, k), constants, f, A[k], B[k], True)
    return A, B


@njit(cache=True)
def _rk4(x, u, leader_velocity, distance, constants, h, jacobians,
         chain=False):
    """One RK4 step of every stage: (x_next, Ad, Bd), the sensitivities by
    `rk4_generated.quadrotor_sensitivity` (empty without ``jacobians``).
    With ``chain`` the stages are one rollout from x[0] (x_next[k - 1] the
    start of stage k, M the rows of u, only x[0] read; one call instead
    of one a stage, whose allocations cost single shooting about a third
    of its rollout)."""
    M, nx, nu = (u.shape[0] if chain else x.shape[0]), 12, 4
    K = M if jacobians else 0
    x_next, Ad, Bd = np.empty((M, nx)), np.empty((K, nx, nx)), \
        np.empty((K, nx, nu))
    # [A | B], J_1 and J_3, J_2 and their weighted sum, one after the
    # other (`rk4_generated`).
    work = np.zeros(4 * nx * (nx + nu))
    F = work[:nx * (nx + nu)].reshape(nx, nx + nu)
    A, B = F[:, :nx], F[:, nx:]
    point, f, k_sum = np.empty(nx), np.empty(nx), np.empty(nx)
    start = np.empty(nx)
    for k in range(M):
        v, d, uk = stage(leader_velocity, k), stage(distance, k), u[k]
        for j in range(nx):
            start[j] = x_next[k - 1, j] if chain and k > 0 else x[k, j]
            point[j] = start[j]
        for i in range(4):
            _derivatives(point, uk, v, d, constants, f, A, B, jacobians)
            # k_1 + 2 k_2 + 2 k_3 + k_4 and the next point (by hand: a
            # call with these arrays costs more than its arithmetic).
            c = 0.5 * h if i < 2 else h
            weight = 1.0 if i == 0 or i == 3 else 2.0
            for j in range(nx):
                k_sum[j] = (k_sum[j] if i > 0 else 0.0) + weight * f[j]
                point[j] = start[j] + c * f[j]
            if jacobians:
                quadrotor_sensitivity(i, h, work, Ad, Bd, k)
        for j in range(nx):
            x_next[k, j] = start[j] + (h / 6.0) * k_sum[j]
    return x_next, Ad, Bd


@njit(cache=True)
def _stage_residuals(x, u, target, actuation, max_tilt, jacobians,
                     extra_rows):
    """(r, Jx, Ju) of the stage cost, per stage (compiled): [x_ref - x (12,
    the angles wrapped), act_l - u (4), the tilt beyond +-max_tilt (2)],
    then ``extra_rows`` rows left to the caller (r unset, Jacobians zero);
    without ``jacobians`` Jx and Ju have no stages."""
    M = x.shape[0]
    r = np.empty((M, 18 + extra_rows))
    K = M if jacobians else 0
    Jx = np.zeros((K, 18 + extra_rows, 12))
    Ju = np.zeros((K, 18 + extra_rows, 4))
    for k in range(M):
        t, a = stage(target, k), stage(actuation, k)
        for j in range(12):
            r[k, j] = t[j] - x[k, j]
        for j in range(9, 12):  # wrap_angle, to (-pi, pi]
            r[k, j] = np.pi - np.mod(np.pi - r[k, j], 2.0 * np.pi)
        for j in range(4):
            r[k, 12 + j] = a[j] - u[k, j]
        for j in range(2):
            tilt = x[k, 9 + j]
            r[k, 16 + j] = min(max(tilt, -max_tilt), max_tilt) - tilt
        if jacobians:
            for j in range(12):
                Jx[k, j, j] = -1.0
            for j in range(4):
                Ju[k, 12 + j, j] = -1.0
            for j in range(2):
                Jx[k, 16 + j, 9 + j] = -1.0 if abs(x[k, 9 + j]) > max_tilt \
                    else 0.0
    return r, Jx, Ju


@njit(cache=True)
def _terminal_residuals(x, target):
    """x_ref - x of the first row of `target`, the angles wrapped (as
    `_stage_residuals`)."""
    r = np.empty(12)
    for j in range(12):
        r[j] = target[0, j] - x[j]
    for j in range(9, 12):
        r[j] = np.pi - np.mod(np.pi - r[j], 2.0 * np.pi)
    return r


_MINUS_EYE = -np.eye(12)
_MINUS_EYE.setflags(write=False)


@njit(cache=True)
def _plan_residuals(X, U, leader_velocity, distance, constants, h, target,
                    actuation, max_tilt, extra_rows):
    """`QuadrotorFollowerModel.plan_residuals` compiled: X (N+1, 12)."""
    N = U.shape[0]
    x = X[:N]
    x_next = _rk4(x, U, leader_velocity, distance, constants, h, False)[0]
    r = _stage_residuals(x, U, target, actuation, max_tilt, False,
                         extra_rows)[0]
    return x_next, r, _terminal_residuals(X[N], target)


def rotor_limited_inputs(params, box_lower, box_upper):
    """The input constraint (C, lower, upper) on u = [tau_x, tau_y, tau_z,
    T]: the rotor limits 0 <= u_i^2 <= w_max^2, linear in u through the
    wrench mapper M (u^2 = M u), scaled by w_max^2 (rows M / w_max^2 in
    [0, 1]), intersected with the box ``box_lower <= u <= box_upper``.

    A side of the box that the rotor limits imply is left out (its bound
    infinite; a row with neither side is dropped): within the rotor limits
    entry j of the wrench ranges over [sum(min(F_j, 0)), sum(max(F_j, 0))]
    w_max^2 (F = M^-1). With Table 2.2, |tau_z| <= 0.848 N m and T <= 28.27
    N follow from the rotor limits, so the thesis' |tau_z| <= 1 and T <=
    28.27 add nothing; an implied side kept would make the active set
    degenerate (T = 28.27 is all four rotors at their limit)."""
    square = params.max_rotor_speed**2
    mapper = params.wrench_mapper_matrix()
    wrench = np.linalg.inv(mapper)  # [tau, T] = wrench @ u^2
    reach_low = np.minimum(wrench, 0.0).sum(axis=1) * square
    reach_high = np.maximum(wrench, 0.0).sum(axis=1) * square
    tol = 1e-9 * (1.0 + np.abs(reach_high - reach_low))
    lower = np.where(box_lower <= reach_low + tol, -np.inf, box_lower)
    upper = np.where(box_upper >= reach_high - tol, np.inf, box_upper)
    kept = np.isfinite(lower) | np.isfinite(upper)
    C = np.vstack([mapper / square, np.eye(4)[kept]])
    return (C, np.concatenate([np.zeros(4), lower[kept]]),
            np.concatenate([np.ones(4), upper[kept]]))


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
    nr, nr_terminal = 18, 12

    def __init__(self, params=None, max_torque=1.0, min_thrust=6.0,
                 max_thrust=35.0, max_tilt=MAX_TILT):
        self.params = (params or QuadrotorParams()).validate()
        if not 0 < max_tilt < np.pi / 2:
            raise ValueError(f"max_tilt must be in (0, pi/2) rad, got "
                             f"{max_tilt!r}")
        self.max_tilt = float(max_tilt)
        # [m, gravity, Jx, Jy, Jz] for the compiled model.
        self._constants = np.concatenate(
            [[self.params.mass, self.params.gravity],
             np.asarray(self.params.inertia, dtype=float)])
        for name, value in (("max_torque", max_torque),
                            ("min_thrust", min_thrust),
                            ("max_thrust", max_thrust)):
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be positive and finite, got "
                                 f"{value!r}")
        top = min(max_thrust, self.params.max_total_thrust)
        if not min_thrust < top:
            raise ValueError(f"min_thrust {min_thrust!r} must be below the "
                             f"largest thrust {top!r}")
        # The thesis' box on [tau, T] (SPEC 4.1) ...
        self.box_lower = np.array([-max_torque] * 3 + [min_thrust])
        self.box_upper = np.array([max_torque] * 3 + [top])
        self.input_matrix, self.input_lower, self.input_upper = \
            rotor_limited_inputs(self.params, self.box_lower, self.box_upper)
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
        self.residual_x_pattern = np.zeros((18, 12), dtype=bool)
        self.residual_x_pattern[:12, :] = np.eye(12, dtype=bool)
        self.residual_x_pattern[16, 9] = self.residual_x_pattern[17, 10] = True
        self.residual_u_pattern = np.zeros((18, 4), dtype=bool)
        self.residual_u_pattern[12:16, :] = np.eye(4, dtype=bool)
        self.terminal_x_pattern = np.eye(12, dtype=bool)

    def dynamics(self, x, u, p):
        return _dynamics(*stage_arrays(x, u, p), self._constants)

    def dynamics_jacobians(self, x, u, p):
        return _dynamics_jacobians(*stage_arrays(x, u, p), self._constants)

    def rk4(self, x, u, p, h, jacobians=True):
        """One RK4 step of length h per stage: (x_next, Ad, Bd), Ad and Bd
        the exact Jacobians of the discrete map (empty without
        ``jacobians``)."""
        return _rk4(*stage_arrays(x, u, p), self._constants, h, jacobians)

    def stage_residuals(self, x, u, ref, jacobians=True, extra_rows=0):
        """r = [g* - g, v_ref - v, w_l - w, rpy_l - rpy, act_l - u,
        tilt]: the last two, the attitude limit, are what roll and pitch
        exceed +-max_tilt by (zero inside: a soft bound, Gauss-Newton on a
        hinge; the Riccati backend takes no state bounds). Without
        ``jacobians`` Jx and Ju are empty. ``extra_rows`` rows follow,
        unset, for the caller (`ClearanceModel`)."""
        return _stage_residuals(
            np.ascontiguousarray(x, dtype=float),
            np.ascontiguousarray(u, dtype=float), self._target(ref),
            np.ascontiguousarray(ref["leader_actuation"], dtype=float),
            self.max_tilt, jacobians, extra_rows)

    @staticmethod
    def _target(ref):
        """The reference of the state, per stage or held (K, 12)."""
        return np.concatenate([ref["bearing"], ref["velocity_reference"],
                               ref["leader_rates"], ref["leader_rpy"]],
                              axis=1)

    def terminal_residuals(self, x, ref):
        """(x_ref - x (the angles wrapped), its Jacobian -I (shared, read
        only))."""
        return _terminal_residuals(np.ascontiguousarray(x, dtype=float),
                                   self._target(ref)), _MINUS_EYE

    def plan_residuals(self, X, U, p, ref, h, extra_rows=0):
        """`rk4` (no sensitivities) of the stages X[:N], U, `stage_residuals`
        there (no Jacobians; ``extra_rows`` unset rows) and
        `terminal_residuals` at X[N], in one compiled call: (x_next, r,
        rN), the same values (a step on kept Jacobians needs nothing
        else)."""
        X = plan_states(X, U, self.nx, self.nu)
        _, u, velocity, distance = stage_arrays(X[:-1], U, p)
        return _plan_residuals(
            X, u, velocity, distance, self._constants, h, self._target(ref),
            np.ascontiguousarray(ref["leader_actuation"], dtype=float),
            self.max_tilt, extra_rows)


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
    and d are held over the horizon. ``max_tilt`` bounds the planned roll
    and pitch softly: weight T on what they exceed it by.
    """

    def __init__(self, desired_bearing=(0.6, 0.6, 0.52915), horizon=80,
                 period=0.001, weights=None, solver="auto", params=None,
                 bearing_velocity_gain=0.0,
                 stage_scale=1.0, jacobian_interval=1, max_tilt=MAX_TILT,
                 disturbance_observer=True, clearance=None):
        self.weights = diagonal_weights(TUNED_WEIGHTS, weights,
                                        "quadrotor follower")
        w = self.weights
        from bearing_formation.systems.mpc.clearance import (
            quadrotor_point_velocity)
        model, clearance_weights = self.with_clearance(
            QuadrotorFollowerModel(params, max_tilt=max_tilt), clearance,
            quadrotor_point_velocity, V, [])
        super().__init__(
            model, horizon, period,
            np.concatenate([w["C"], w["D"], w["E"], w["F"], w["T"],
                            clearance_weights]),
            np.concatenate([w["G"], w["H"], w["I"]]), solver, stage_scale,
            jacobian_interval)
        self.desired_bearing = normalized_desired_bearing(desired_bearing)
        self.set_bearing_velocity_gain(bearing_velocity_gain)
        self.DeclareVectorInputPort("follower_state", 12)
        self.DeclareVectorInputPort("bearing", 3)
        self.DeclareVectorInputPort("leader_message", MESSAGE_SIZE)
        self.DeclareVectorInputPort("distance", 1)
        if self.clearance is not None and self.clearance.neighbours:
            self.DeclareVectorInputPort(
                "neighbour_states", 6 * len(self.clearance.neighbours))
        self.declare_command_output()
        self._desired_row = self.desired_bearing[None]
        self._velocity_metric = ClearanceRows.metric(self.weights["D"][0:3])
        rows = self.clearance
        self._clearance_arguments = fixed_clearance_arguments(rows)
        self._ramp = -1.0 if rows is None or rows.ramp is None else rows.ramp
        self._speed_margin = 0.0 if rows is None else rows.SPEED_MARGIN
        self._inertia = np.asarray(self.model.params.inertia, dtype=float)
        self._mass = self.model.params.mass
        p = self.model.params
        # What full thrust and gravity add to |v| over the horizon [m/s].
        self._speed_gain = (4.0 * p.thrust_coefficient * p.max_rotor_speed**2
                            / p.mass + p.gravity) * self.qp.N * self.qp.h
        #: Offset-free by default (a worn rotor): the wrench the plant
        #: lacks, integrated from the one-step prediction error of the body
        #: rates and the vertical velocity, added to the command. Without
        #: a fault it stays near zero (the 50-s team's results agree to
        #: three digits with it off).
        self.disturbance_observer = bool(disturbance_observer)
        self._disturbance_index = self.DeclareDiscreteState(4)
        p = self.model.params
        self._disturbance_limit = 0.5 * np.abs(np.linalg.inv(
            p.wrench_mapper_matrix())) @ np.full(4, p.max_rotor_speed**2)

    #: Largest speed [m/s] the bearing guidance adds to the leader's.
    GUIDANCE_SPEED = 0.3

    #: Gain of the disturbance integrator per step (time constant 50 ms
    #: at 1-ms steps).
    DISTURBANCE_GAIN = 0.02

    def update_extra_state(self, context, discrete_state):
        """The disturbance estimate, when `disturbance_observer` is on: the
        plan predicted the body rates w and the velocity v one step on;
        what the plant did less is the wrench deficit
        [-J dw, -m (R e_z) . dv] / Ts, integrated (compiled:
        `disturbance_update`)."""
        self._observe(context, discrete_state,
                      self._problem_ports[0].Eval(context))

    def _observe(self, context, discrete_state, state):
        if not self.disturbance_observer:
            return
        values = context.get_discrete_state()
        plan = values.get_value(self._plan_index)
        if plan[0] == 0.0:
            return
        # Anti-windup: rotors at their limits read as a deficit too; no
        # estimate beyond half of what the rotors can give per component.
        estimate = disturbance_update(
            plan, state, values.get_value(self._disturbance_index),
            self._inertia, self._mass, self.period, self.DISTURBANCE_GAIN,
            self._disturbance_limit)
        if estimate.size:
            discrete_state.set_value(self._disturbance_index, estimate)

    def applied_command(self, command, discrete_state):
        if not self.disturbance_observer:
            return command
        return command + discrete_state.get_value(self._disturbance_index)

    def problem(self, state, bearing, message, distance,
                neighbour_states=None):
        """(x0, params, reference) from the input values: `state` (12),
        `bearing` (3), `message` (MESSAGE_SIZE), `distance` and, with
        neighbours among the clearance rows, their states (6 each)."""
        state, bearing, message, neighbour_states = self.problem_arrays(
            (("state", state, 12), ("bearing", bearing, 3),
             ("message", message, MESSAGE_SIZE)), neighbour_states)
        return self._problem(state, bearing, message, distance,
                             neighbour_states)

    def _problem(self, state, bearing, message, distance, neighbour_states):
        """`problem` from contiguous float arrays (the input ports' values
        are; one compiled call: `quadrotor_problem`)."""
        self.check_distance(distance)
        rows = self.clearance
        arguments = self._clearance_arguments
        if arguments is None:  # obstacles or neighbours: this step's
            arguments = clearance_arguments(
                rows, rows.obstacle_rows(state[0:3]) if rows.obstacles
                else None, neighbour_states)
        x0, velocity_reference, normals, bounds, far = quadrotor_problem(
            state, bearing, message, distance, self.desired_bearing,
            self.bearing_velocity_gain, self.GUIDANCE_SPEED, self.qp.N,
            self.qp.h, arguments, self._ramp, self._speed_margin,
            self._speed_gain, self._velocity_metric)
        params = {"leader_velocity": message[None, 0:3],
                  "distance": np.array([[distance]])}
        reference = {"bearing": self._desired_row,
                     "velocity_reference": velocity_reference,
                     "leader_rates": message[None, 3:6],
                     "leader_rpy": message[None, 6:9],
                     "leader_actuation": message[None, 9:13]}
        if rows is not None:
            reference.update(clearance_normals=normals,
                             clearance_bounds=bounds, clearance_far=far)
        return x0, params, reference

    def read_problem(self, context, state=None):
        neighbours = None if self._neighbour_port is None else \
            self._neighbour_port.Eval(context)
        ports = self._problem_ports
        return self._problem(ports[0].Eval(context) if state is None
                            else state, self.bearing_input(context),
                            ports[2].Eval(context),
                            float(ports[3].Eval(context)[0]), neighbours)

    def read_inputs(self, context, discrete_state):
        state = self._problem_ports[0].Eval(context)
        self._observe(context, discrete_state, state)
        return self.read_problem(context, state)

    def initial_input(self, reference):
        return reference["leader_actuation"][0]
