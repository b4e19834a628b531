"""Ground follower MPC for a unicycle (Sec. 5.2-5.3, App. D, SPEC 4.2).

The thesis modelled the UGV as a holonomic 3-D point and zeroed z
afterwards. Here the follower is a unicycle: the MPC predicts the bearing
rate together with the unicycle's own heading, its inputs are the unicycle
commands (v, w), and the wheel-speed limits are linear constraints of the
QP (|v +- w d / 2| <= r w_max).

What the task fixes is g* in the follower's own frame. With r = rho (cos
alpha, sin alpha) the leader's horizontal position in that frame and
a = Rz(theta)^T v_l the leader's horizontal velocity in it,

    rho'   = a . e_rho - v cos(alpha)
    alpha' = (a . e_alpha + v sin(alpha)) / rho - w

so w sets alpha at any bearing and v sets rho whenever the leader is not
abeam (cos(alpha) != 0): the bearing is fully actuated through any leader
motion; the relative heading is the free (zero) dynamics, stable while the
leader is ahead (`bearing_inversion`). rho* follows from the leader's
height h = d g_z and g*: rho* = h |g*_xy| / g*_z (a ground leader, g*_z = 0,
leaves rho free: bearing-only sensing fixes no scale).

The cost (weights named as in the thesis, entries ours, see the README):

* ``L``: the bearing error g_ref,k - g_k in the follower's own frame (3),
  where g_ref,k is the bearing whose (rho, alpha) decay from the measured
  ones towards (rho*, alpha*) at the rate k (``bearing_velocity_gain``)
  over the horizon: the stable error dynamics the MPC is asked to follow;
* ``M``: (v, w) against the inversion of that error dynamics at the start
  of the horizon, (v_ref, w_ref) of `bearing_inversion` (2): the
  cost-to-go an 80-ms horizon cannot see (the bearing terms alone would
  spend the whole wheel budget on the fastest channel, turning);
* ``K``: undirected edges only (App. D): the leader's bearing to the
  follower, g_12 = -Rz(theta - chi) g with chi the leader's course, against
  its desired value (3); zero for a directed edge;
* ``N`` and ``KN``: the terminal own-frame and leader-frame bearing errors.

Until it first comes within APPROACH_RADII[0] of the formation point of
the leader's frame, the follower drives there (see `bearing_inversion`),
so that the free relative heading starts near rest.

The residuals are nonlinear in (g, theta): Gauss-Newton linearises them
every step like the dynamics.
"""

import math

import numpy as np
from numba import njit

from bearing_formation.systems.bearing import normalized_desired_bearing, rotation_z
from bearing_formation.systems.checks import require_positive
from bearing_formation.systems.mpc import follower_inputs
from bearing_formation.systems.mpc.clearance import ClearanceRows
from bearing_formation.systems.mpc.follower import FollowerMpc, diagonal_weights
from bearing_formation.systems.mpc.kernels import (
    plan_states,
    stage,
    stage_arrays,
)
from bearing_formation.systems.mpc.leader_estimate import LeaderVelocityFusion
from bearing_formation.systems.mpc.rk4_generated import unicycle_sensitivity
from bearing_formation.systems.unicycle import UnicycleParams

MESSAGE_SIZE = 5  # leader v (3, world), heading rate, heading

TUNED_WEIGHTS = {
    "L": [1000.0] * 3,
    "M": [100.0, 1.0],  # v, w against the inversion's (v_ref, w_ref)
    "K": [1000.0] * 3,  # undirected edges only
    "N": [1.0e4] * 3,
    "KN": [1.0e4] * 3,  # undirected edges only
}

# cos(alpha)^2 below which the range command fades out (the leader near
# abeam, where v cannot move rho: |alpha| > 72 deg).
ABEAM_COS2 = 0.1
# Offsets [m] to the formation point of the leader's frame within which
# the approach hands over to the bearing hold (see `bearing_inversion`).
APPROACH_RADII = (1.0, 1.5)


@njit(cache=True, inline="always")
def _polar(g, distance, g_star):
    """(rho, alpha, alpha - alpha* wrapped, height, cot, rho*) of the
    bearing g at distance d (see `bearing_inversion`)."""
    rho = max(distance * math.hypot(g[0], g[1]), 1e-3)
    alpha = math.atan2(g[1], g[0])
    alpha_error = alpha - math.atan2(g_star[1], g_star[0])
    alpha_error = math.atan2(math.sin(alpha_error), math.cos(alpha_error))
    height = distance * g[2]
    if g_star[2] > 1e-6 and height > 1e-6:
        cot = math.hypot(g_star[0], g_star[1]) / g_star[2]
    else:
        cot = 0.0
    rho_star = height * cot if cot > 0.0 else rho
    return rho, alpha, alpha_error, height, cot, rho_star


@njit(cache=True, inline="always")
def _offset(rho, alpha, alpha_error, rho_star, heading, course):
    """The formation point of the leader's frame: offset = (p_l - p_f) -
    rho* (cos, sin)(chi + alpha*) (horizontal, world), and its length."""
    beta = heading + alpha
    target = course + alpha - alpha_error
    ox = rho * math.cos(beta) - rho_star * math.cos(target)
    oy = rho * math.sin(beta) - rho_star * math.sin(target)
    return ox, oy, math.hypot(ox, oy)


@njit(cache=True)
def approach_offset(g, distance, heading, g_star, course):
    """The offset of `bearing_inversion` alone (the approach's latch)."""
    rho, alpha, alpha_error, _, _, rho_star = _polar(g, distance, g_star)
    return _offset(rho, alpha, alpha_error, rho_star, heading, course)[2]


@njit(cache=True)
def bearing_inversion(g, distance, heading, leader_velocity, g_star, gain,
                      horizon, step, max_speed, half_track, course, holding):
    """The unicycle's bearing guidance (compiled): the commands (v, w) that
    make the leader's horizontal position in the follower's frame,
    r = rho (cos alpha, sin alpha), follow

        rho'   = rho*' - k (rho - rho*),   alpha' = -k (alpha - alpha*),

    by inverting the kinematics of the module docstring (v fades out while
    the leader is near abeam, cos(alpha)^2 < ABEAM_COS2), and the bearings
    g_ref (horizon + 1, 3) along that error dynamics at t = 0, step, ...
    (v, w) are brought within the wheel limits |v| + |w| half_track <=
    max_speed turning first: w keeps the leader ahead, v only closes the
    range.

    Until the follower is ``holding`` (a latch the caller keeps, see
    `UnicycleFollowerMpc`), it first drives forward to the formation point
    of the leader's frame, where the leader is seen at g* with the
    follower's heading along the leader's course (chi): its offset to the
    follower, from the bearing, d and chi only, decides the blend lambda of
    the two commands (1 beyond APPROACH_RADII[1], 0 within [0]). That
    point is one of the one-parameter family of places (rho*, alpha*) on
    the circle about the leader, the one with relative heading 0: arriving
    there leaves the zero dynamics at rest instead of wherever the bearing
    happened to settle (where two followers could meet).

    g* with g*_z = 0 (or a leader at the follower's height) leaves rho
    free: rho* = rho. Returns (v, w, g_ref, offset, lambda)."""
    c, s = math.cos(heading), math.sin(heading)
    ax = c * leader_velocity[0] + s * leader_velocity[1]
    ay = -s * leader_velocity[0] + c * leader_velocity[1]
    rho, alpha, alpha_error, height, cot, rho_star = _polar(g, distance,
                                                            g_star)
    ca, sa = math.cos(alpha), math.sin(alpha)
    rho_star_rate = leader_velocity[2] * cot
    closing = ax * ca + ay * sa - rho_star_rate + gain * (rho - rho_star)
    v = closing * ca / max(ca * ca, ABEAM_COS2)
    # The turn rate alpha needs at v = 0 gets the wheels first; w then
    # takes in what the (limited) v does to alpha, and v what is left.
    top_rate = max_speed / half_track
    turn = (-ax * sa + ay * ca) / rho + gain * alpha_error
    budget = max_speed - min(abs(turn), top_rate) * half_track
    v = min(max(v, -budget), budget)
    w = min(max(turn + v * sa / rho, -top_rate), top_rate)
    budget = max_speed - abs(w) * half_track
    v = min(max(v, -budget), budget)
    ox, oy, offset = _offset(rho, alpha, alpha_error, rho_star, heading,
                             course)
    lam = 0.0 if holding else min(max(
        (offset - APPROACH_RADII[0]) / (APPROACH_RADII[1] - APPROACH_RADII[0]),
        0.0), 1.0)
    if lam > 0.0:
        # Forward along the leader's velocity plus k times the offset.
        vx = leader_velocity[0] + gain * ox
        vy = leader_velocity[1] + gain * oy
        speed = math.hypot(vx, vy)
        direction = math.atan2(vy, vx) if speed > 1e-3 else course
        error = direction - heading
        error = math.atan2(math.sin(error), math.cos(error))
        w_go = min(max(2.0 * gain * error, -top_rate), top_rate)
        v_go = min(max(0.0, vx * c + vy * s),
                   max_speed - abs(w_go) * half_track)
        v = lam * v_go + (1.0 - lam) * v
        w = lam * w_go + (1.0 - lam) * w
    g_ref = np.empty((horizon + 1, 3))
    for k in range(horizon + 1):
        t = k * step
        decay = math.exp(-gain * t)
        a_k = alpha - alpha_error * (1.0 - decay)
        h_k = height + leader_velocity[2] * t
        r_k = (h_k * cot if cot > 0.0 else rho) + (rho - rho_star) * decay
        norm = math.sqrt(r_k * r_k + h_k * h_k)
        g_ref[k, 0] = r_k * math.cos(a_k) / norm
        g_ref[k, 1] = r_k * math.sin(a_k) / norm
        g_ref[k, 2] = h_k / norm
    return v, w, g_ref, offset, lam


@njit(cache=True, inline="always")
def _derivatives(x, u, vl, d, f, A, B, jacobians):
    """f(x, u) of one stage into ``f`` and, with ``jacobians``, the
    structural nonzeros of A = df/dx and B = df/du into ``A``, ``B``."""
    g0, g1, g2 = x[0], x[1], x[2]
    c, s = np.cos(x[3]), np.sin(x[3])
    v, w = u[0], u[1]
    # a = (Rz(theta)^T v_l - v e_x) / d
    b0 = c * vl[0] + s * vl[1]
    b1 = -s * vl[0] + c * vl[1]
    a0 = (b0 - v) / d
    a1 = b1 / d
    a2 = vl[2] / d
    ga = g0 * a0 + g1 * a1 + g2 * a2
    f[0] = a0 - g0 * ga + w * g1
    f[1] = a1 - g1 * ga - w * g0
    f[2] = a2 - g2 * ga
    f[3] = w
    if not jacobians:
        return
    g = (g0, g1, g2)
    a = (a0, a1, a2)
    Sg = (-g1, g0, 0.0)
    for i in range(3):
        # P = I - g g^T; da/dtheta = (b1, -b0, 0) / d.
        P0 = (1.0 if i == 0 else 0.0) - g[i] * g0
        P1 = (1.0 if i == 1 else 0.0) - g[i] * g1
        for j in range(3):
            A[i, j] = -g[i] * a[j] - (ga if i == j else 0.0)
        A[i, 3] = (P0 * b1 - P1 * b0) / d
        B[i, 0] = -P0 / d
        B[i, 1] = -Sg[i]
    A[0, 1] += w
    A[1, 0] -= w
    B[3, 1] = 1.0


@njit(cache=True)
def _dynamics(x, u, leader_velocity, distance):
    """The prediction model's right-hand side, per stage (compiled)."""
    f = np.empty_like(x)
    A, B = np.zeros((4, 4)), np.zeros((4, 2))
    for k in range(x.shape[0]):
        _derivatives(x[k], u[k], stage(leader_velocity, k),
                     stage(distance, k), f[k], A, B, False)
    return f


@njit(cache=True)
def _dynamics_jacobians(x, u, leader_velocity, distance):
    """(A, B) = d f / d(x, u) of `_dynamics`, per stage (compiled)."""
    M = x.shape[0]
    A, B = np.zeros((M, 4, 4)), np.zeros((M, 4, 2))
    f = np.empty(4)
    for k in range(M):
        _derivatives(x[k], u[k], stage(leader_velocity, k),
                     stage(distance, k), f, A[k], B[k], True)
    return A, B


@njit(cache=True)
def _rk4(x, u, leader_velocity, distance, h, jacobians, chain=False):
    """One RK4 step of every stage: (x_next, Ad, Bd), the sensitivities by
    `rk4_generated.unicycle_sensitivity` (empty without ``jacobians``);
    with ``chain`` one rollout from x[0] (see the quadrotor's `_rk4`)."""
    M, nx, nu = (u.shape[0] if chain else x.shape[0]), 4, 2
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
            _derivatives(point, uk, v, d, f, A, B, jacobians)
            # k_1 + 2 k_2 + 2 k_3 + k_4 and the next point (by hand: a
            # call with these arrays costs more than its arithmetic).
            c = 0.5 * h if i < 2 else h
            weight = 1.0 if i == 0 or i == 3 else 2.0
            for j in range(nx):
                k_sum[j] = (k_sum[j] if i > 0 else 0.0) + weight * f[j]
                point[j] = start[j] + c * f[j]
            if jacobians:
                unicycle_sensitivity(i, h, work, Ad, Bd, k)
        for j in range(nx):
            x_next[k, j] = start[j] + (h / 6.0) * k_sum[j]
    return x_next, Ad, Bd


@njit(cache=True)
def _stage_residuals(x, u, bearing, input_reference, leader_heading,
                     reverse_bearing, bearing_scale, sign, jacobians,
                     extra_rows):
    """(r, Jx, Ju) of the stage cost, per stage (compiled): [s_g (g_ref -
    g) (3), v_ref - v, w_ref - w, leader-frame bearing error (3)], s_g the
    ``bearing_scale`` (1 - 0.9 lambda of `bearing_inversion`), then
    ``extra_rows`` rows left to the caller (r unset, Jacobians zero)."""
    M = x.shape[0]
    r = np.empty((M, 8 + extra_rows))
    K = M if jacobians else 0  # no Jacobians without ``jacobians``
    Jx = np.zeros((K, 8 + extra_rows, 4))
    Ju = np.zeros((K, 8 + extra_rows, 2))
    for k in range(M):
        g0, g1, g2, theta = x[k, 0], x[k, 1], x[k, 2], x[k, 3]
        g_ref, u_ref = stage(bearing, k), stage(input_reference, k)
        g12_star = stage(reverse_bearing, k)
        # s Rz(theta - chi) g: the edge's bearing in the leader's frame.
        cp = np.cos(theta - stage(leader_heading, k))
        sp = np.sin(theta - stage(leader_heading, k))
        b0 = sign * (cp * g0 - sp * g1)
        b1 = sign * (sp * g0 + cp * g1)
        b2 = sign * g2
        scale = stage(bearing_scale, k)
        r[k, 0] = scale * (g_ref[0] - g0)
        r[k, 1] = scale * (g_ref[1] - g1)
        r[k, 2] = scale * (g_ref[2] - g2)
        r[k, 3] = u_ref[0] - u[k, 0]
        r[k, 4] = u_ref[1] - u[k, 1]
        r[k, 5] = g12_star[0] - b0
        r[k, 6] = g12_star[1] - b1
        r[k, 7] = g12_star[2] - b2
        if not jacobians:
            continue
        Jx[k, 0, 0] = Jx[k, 1, 1] = Jx[k, 2, 2] = -scale
        Ju[k, 3, 0] = Ju[k, 4, 1] = -1.0
        Jx[k, 5, 0], Jx[k, 5, 1] = -sign * cp, sign * sp
        Jx[k, 6, 0], Jx[k, 6, 1] = -sign * sp, -sign * cp
        Jx[k, 7, 2] = -sign
        Jx[k, 5, 3], Jx[k, 6, 3] = b1, -b0  # -S_Z (s R g)
    return r, Jx, Ju


def _floats(ref, key):
    """The reference's entry `key` as a contiguous float array (what the
    kernels take)."""
    return np.ascontiguousarray(ref[key], dtype=float)


#: The stage residuals' rows that the terminal cost has.
_TERMINAL_ROWS = np.array([0, 1, 2, 5, 6, 7])


@njit(cache=True)
def _terminal_residuals(x, bearing, input_reference, leader_heading,
                        reverse_bearing, bearing_scale, sign):
    """The `_TERMINAL_ROWS` of `_stage_residuals` at the one state x (4,)
    (no input), bearing (3,): (r (6,), Jx (6, 4)). One call instead of the
    stage kernel's and two fancy indexings (8.6 -> 3 us a step)."""
    r, Jx, _ = _stage_residuals(
        x.reshape((1, 4)), np.zeros((1, 2)), bearing.reshape((1, 3)),
        input_reference, leader_heading, reverse_bearing,
        bearing_scale[:, 0], sign, True, 0)
    rows = _TERMINAL_ROWS.size
    rN, JN = np.empty(rows), np.empty((rows, 4))
    for a in range(rows):
        rN[a] = r[0, _TERMINAL_ROWS[a]]
        for j in range(4):
            JN[a, j] = Jx[0, _TERMINAL_ROWS[a], j]
    return rN, JN


class UnicycleFollowerModel:
    """Prediction model: bearing rate of a unicycle follower + its heading.

    x = [g (3), theta], u = [v, w]; parameters ``leader_velocity`` (3,
    world) and ``distance`` (1)::

        g'     = P (Rz(theta)^T v_l - v e_x) / d - w S g
        theta' = w

    The wheels' 10-ms low-pass filter is not modelled (see the README: the
    plants with a 2-ms filter instead move the errors by a few per cent).
    """

    nx, nu = 4, 2
    nr, nr_terminal = 8, 6

    def __init__(self, params=None, leader_frame_sign=1.0):
        self.params = (params or UnicycleParams()).validate()
        self.leader_frame_sign = float(leader_frame_sign)
        self.input_matrix = self.params.command_to_wheel_speeds()
        limit = self.params.wheel_speed_limit
        self.input_lower = np.full(2, -limit)
        self.input_upper = np.full(2, limit)
        self.A_pattern = np.array([[1, 1, 1, 1]] * 3 + [[0, 0, 0, 0]],
                                  dtype=bool)
        self.B_pattern = np.array([[1, 1]] * 3 + [[0, 1]], dtype=bool)
        rx = np.zeros((8, 4), dtype=bool)
        rx[0:3, 0:3] = np.eye(3, dtype=bool)
        rx[5:8, 0:4] = True
        self.residual_x_pattern = rx
        ru = np.zeros((8, 2), dtype=bool)
        ru[3:5, 0:2] = np.eye(2, dtype=bool)
        self.residual_u_pattern = ru
        tx = np.zeros((6, 4), dtype=bool)
        tx[0:3, 0:3] = np.eye(3, dtype=bool)
        tx[3:6, :] = True
        self.terminal_x_pattern = tx

    def dynamics(self, x, u, p):
        return _dynamics(*stage_arrays(x, u, p))

    def dynamics_jacobians(self, x, u, p):
        return _dynamics_jacobians(*stage_arrays(x, u, p))

    def rk4(self, x, u, p, h, jacobians=True):
        """One RK4 step of length h per stage: (x_next, Ad, Bd), Ad and Bd
        the exact Jacobians of the discrete map (empty without
        ``jacobians``)."""
        return _rk4(*stage_arrays(x, u, p), h, jacobians)

    def stage_residuals(self, x, u, ref, jacobians=True, extra_rows=0):
        """(r, Jx, Ju) of the stage cost (see `_stage_residuals`), with
        ``extra_rows`` unset rows after the model's for the caller
        (`ClearanceModel`)."""
        return _stage_residuals(
            np.ascontiguousarray(x, dtype=float),
            np.ascontiguousarray(u, dtype=float),
            _floats(ref, "bearing"), _floats(ref, "input_reference"),
            _floats(ref, "leader_heading")[:, 0],
            _floats(ref, "reverse_bearing"),
            _floats(ref, "bearing_scale")[:, 0], self.leader_frame_sign,
            jacobians, extra_rows)

    def terminal_residuals(self, x, ref):
        """[g_ref - g, leader-frame bearing error]: those rows of the stage
        residuals, at the end of the horizon."""
        x = np.ascontiguousarray(x, dtype=float)
        if x.shape != (4,):
            raise ValueError(f"terminal state must have 4 entries, got shape "
                             f"{x.shape}")
        return _terminal_residuals(
            x,
            _floats(ref, "bearing_terminal"),
            _floats(ref, "input_reference"),
            _floats(ref, "leader_heading_terminal"),
            _floats(ref, "reverse_bearing"), _floats(ref, "bearing_scale"),
            self.leader_frame_sign)

    def plan_residuals(self, X, U, p, ref, h, extra_rows=0):
        """`rk4` (no sensitivities) of the stages X[:N], U, `stage_residuals`
        there (no Jacobians; ``extra_rows`` unset rows) and
        `terminal_residuals` at X[N], in one compiled call: (x_next, r,
        rN), the same values (a step on kept Jacobians needs nothing
        else; the three calls cost about 10 us more)."""
        X = plan_states(X, U, self.nx, self.nu)
        _, u, velocity, distance = stage_arrays(X[:-1], U, p)
        return _plan_residuals(
            X, u, velocity, distance, h, _floats(ref, "bearing"),
            _floats(ref, "input_reference"), _floats(ref, "leader_heading"),
            _floats(ref, "reverse_bearing"), _floats(ref, "bearing_scale"),
            _floats(ref, "bearing_terminal"),
            _floats(ref, "leader_heading_terminal"), self.leader_frame_sign,
            extra_rows)


@njit(cache=True)
def _plan_residuals(X, U, leader_velocity, distance, h, bearing,
                    input_reference, leader_heading, reverse_bearing,
                    bearing_scale, bearing_terminal, heading_terminal, sign,
                    extra_rows):
    """`UnicycleFollowerModel.plan_residuals` compiled: X (N+1, 4)."""
    N = U.shape[0]
    x = X[:N]
    x_next = _rk4(x, U, leader_velocity, distance, h, False)[0]
    r = _stage_residuals(x, U, bearing, input_reference,
                         leader_heading[:, 0], reverse_bearing,
                         bearing_scale[:, 0], sign, False, extra_rows)[0]
    rN = _terminal_residuals(X[N], bearing_terminal, input_reference,
                             heading_terminal, reverse_bearing,
                             bearing_scale, sign)[0]
    return x_next, r, rN


#: `unicycle_leader_update`'s `fused` without fusion: the low-pass filter.
_LOW_PASS = np.zeros(0)


class UnicycleFollowerMpc(FollowerMpc):
    """Bearing-only follower MPC for a unicycle (SPEC 4.2). Float only.

    .. pydrake_system::

        name: UnicycleFollowerMpc
        input_ports:
        - follower_pose
        - bearing
        - leader_message
        - distance
        output_ports:
        - command

    ``follower_pose = [x, y, z, theta]`` (the position only to see where
    the leader is, with ``leader_velocity_noise``);
    ``bearing`` the measured g to the leader in the follower's heading
    frame; ``leader_message = [v (3, world), heading rate, heading]``;
    ``distance`` the d the prediction uses. ``command = [v, w]`` (feeds the
    unicycle's wheel chain). The leader velocity is low-pass filtered
    (``leader_velocity_filter`` [s]) before use or, given the noise of the
    link (``leader_velocity_noise``, sigma per axis [m/s]), fused with the
    leader position the follower sees, trusted to
    ``leader_position_sigma`` [m] (see `update_extra_state`).
    ``bearing_velocity_gain`` k [1/s] is the rate of the error dynamics the
    bearing is asked to follow (see `bearing_inversion`).
    ``reverse_desired_bearing`` (the leader's bearing to the follower, in
    the leader's frame) makes the edge undirected: the K terms then weigh
    the leader's bearing to the follower against it; for a directed edge
    they are zero (see the module docstring).
    """

    def __init__(self, desired_bearing=(0.6, 0.6, 0.52), horizon=80,
                 period=0.001, weights=None, solver="auto", params=None,
                 reverse_desired_bearing=None, stage_scale=1.0,
                 jacobian_interval=1, bearing_velocity_gain=1.0,
                 leader_velocity_filter=0.2, leader_velocity_noise=None,
                 leader_position_sigma=1e-3, clearance=None):
        self.weights = diagonal_weights(TUNED_WEIGHTS, weights,
                                        "unicycle follower")
        w = self.weights
        undirected = 0.0 if reverse_desired_bearing is None else 1.0
        from bearing_formation.systems.mpc.clearance import (
            unicycle_point_velocity)
        model, clearance_weights = self.with_clearance(
            UnicycleFollowerModel(params, 1.0 - 2.0 * undirected), clearance,
            unicycle_point_velocity(
                0.0 if clearance is None else clearance.look_ahead),
            [3], [0, 1])
        super().__init__(model, horizon, period,
                         np.concatenate([w["L"], w["M"],
                                         undirected * w["K"],
                                         clearance_weights]),
                         np.concatenate([w["N"], undirected * w["KN"]]),
                         solver, stage_scale, jacobian_interval)
        self.desired_bearing = normalized_desired_bearing(desired_bearing)
        self.leader_frame_bearing = self.desired_bearing \
            if reverse_desired_bearing is None else \
            normalized_desired_bearing(reverse_desired_bearing,
                                       "reverse desired bearing")
        self.set_bearing_velocity_gain(bearing_velocity_gain)
        self._max_speed = model.params.max_speed
        self._half_track = model.params.wheel_distance / 2.0
        self.leader_velocity_filter = float(require_positive(
            "leader_velocity_filter", leader_velocity_filter))
        self.fusion = None if leader_velocity_noise is None else \
            LeaderVelocityFusion(period, leader_velocity_noise,
                                 leader_position_sigma)
        # [initialised, v (3), course, course rate, p (3)] of the leader.
        self._leader_index = self.DeclareDiscreteState(9)
        # 1 once the approach has handed over to the bearing hold.
        self._holding_index = self.DeclareDiscreteState(1)
        self.DeclareVectorInputPort("follower_pose", 4)
        self.DeclareVectorInputPort("bearing", 3)
        self.DeclareVectorInputPort("leader_message", MESSAGE_SIZE)
        self.DeclareVectorInputPort("distance", 1)
        if self.clearance is not None and self.clearance.neighbours:
            self.DeclareVectorInputPort(
                "neighbour_states", 6 * len(self.clearance.neighbours))
        self.declare_command_output()
        self._reverse_row = self.leader_frame_bearing[None]
        self._kernels = follower_inputs
        self._filter_weight = self.period / (self.leader_velocity_filter
                                             + self.period)
        self._command_metric = ClearanceRows.metric(self.weights["M"])
        self._clearance_arguments = \
            follower_inputs.fixed_clearance_arguments(self.clearance)
        self._look_ahead = 0.0 if self.clearance is None else \
            self.clearance.look_ahead
        self._point_speed_limit = 0.0
        if self.clearance is not None:
            # |q'| <= v + l |w| <= r w_max (1 + 2 l / d) within the wheel
            # limits, which bound the plan's inputs.
            p = self.model.params
            self._point_speed_limit = self.clearance.SPEED_MARGIN * \
                p.wheel_radius * p.wheel_speed_limit * (
                    1.0 + 2.0 * self.clearance.look_ahead / p.wheel_distance)

    def problem(self, pose, bearing, message, distance, course_rate=0.0,
                holding=False, neighbour_states=None):
        """(x0, params, reference); `course_rate` is the estimated rate of
        the leader's course, `holding` the latch of the approach (see
        `update_extra_state`). `pose` (4), `bearing` (3), `message`
        (MESSAGE_SIZE) and, with neighbours among the clearance rows, their
        states (6 each)."""
        pose, bearing, message, neighbour_states = self.problem_arrays(
            (("pose", pose, 4), ("bearing", bearing, 3),
             ("message", message, MESSAGE_SIZE)), neighbour_states)
        self.check_distance(distance)
        leader = np.zeros(6)
        leader[1:4], leader[5] = message[0:3], course_rate
        return self._problem(pose, bearing, message, distance, leader,
                             holding, neighbour_states)

    def _problem(self, pose, bearing, message, distance, leader, holding,
                 neighbour_states):
        """`problem` with the leader's velocity and course rate from the
        estimate `leader` (`_leader_index`'s layout), from contiguous float
        arrays (the input ports' values are) and a checked `distance`; one
        compiled call (`follower_inputs.unicycle_problem`)."""
        inputs = self._kernels
        rows = self.clearance
        arguments = self._clearance_arguments
        if arguments is None:  # obstacles or neighbours: this step's
            fixed = None
            if rows.obstacles:
                theta, look_ahead = float(pose[3]), rows.look_ahead
                fixed = rows.obstacle_rows(np.array([
                    pose[0] + look_ahead * math.cos(theta),
                    pose[1] + look_ahead * math.sin(theta),
                    pose[2] + look_ahead * 0.0]))
            arguments = inputs.clearance_arguments(rows, fixed,
                                                   neighbour_states)
        x0, velocity, g_ref, command, scale, headings, normals, bounds, far \
            = inputs.unicycle_problem(
                pose, bearing, message, distance, leader, holding,
                self.desired_bearing, self.bearing_velocity_gain, self.qp.N,
                self.qp.h, self._max_speed, self._half_track, arguments,
                self._look_ahead, self._point_speed_limit,
                self._command_metric)
        N = self.qp.N
        params = {"leader_velocity": velocity,
                  "distance": np.array([[distance]])}
        # A tenth of the bearing terms stays through the approach
        # (`scale`): it keeps the QP's Hessian well conditioned.
        reference = {"bearing": g_ref[:N], "bearing_terminal": g_ref[N],
                     "input_reference": command, "bearing_scale": scale,
                     "leader_heading": headings[:N, None],
                     "leader_heading_terminal": headings[N:],
                     "reverse_bearing": self._reverse_row}
        if rows is not None:
            reference.update(clearance_normals=normals,
                             clearance_bounds=bounds, clearance_far=far)
        return x0, params, reference

    def read_problem(self, context):
        values = context.get_discrete_state()
        pose, message, distance, bearing = self._own_inputs(context)
        return self._problem(
            pose, bearing, message, distance,
            values.get_value(self._leader_index),
            bool(values.get_value(self._holding_index)[0]),
            None if self._neighbour_port is None else
            self._neighbour_port.Eval(context))

    def read_inputs(self, context, discrete_state):
        """`update_extra_state` and `read_problem` with each input read
        once (two compiled calls)."""
        inputs = self._own_inputs(context)
        leader, holding = self._estimate_leader(context, discrete_state,
                                                *inputs)
        pose, message, distance, bearing = inputs
        return self._problem(pose, bearing, message, distance, leader,
                             holding, None if self._neighbour_port is None
                             else self._neighbour_port.Eval(context))

    def update_extra_state(self, context, discrete_state):
        """Estimates the leader's velocity and the rate of its course (a
        quadrotor leader reports no turn rate: its yaw stays put while its
        path curves).

        Without ``leader_velocity_noise`` the communicated velocity is low-
        pass filtered (time constant ``leader_velocity_filter``). With it,
        the velocity comes from `LeaderVelocityFusion`: the leader's
        position the follower sees, p_f + d Rz(theta) g, fused with the
        communicated velocity of that noise. The course rate is the
        filtered rate of change of the estimated course either way.
        """
        self._estimate_leader(context, discrete_state,
                              *self._own_inputs(context))

    def _own_inputs(self, context):
        """(pose, message, distance (checked), bearing) from the inputs."""
        ports = self._problem_ports
        distance = float(ports[3].Eval(context)[0])
        self.check_distance(distance)
        return (ports[0].Eval(context), ports[2].Eval(context), distance,
                self.bearing_input(context))

    def _estimate_leader(self, context, discrete_state, pose, message,
                         distance, bearing):
        """Writes the new leader estimate and the approach's latch into
        `discrete_state` (`follower_inputs.unicycle_leader_update`);
        returns the last estimate and latch (what this step's problem
        uses)."""
        values = context.get_discrete_state()
        leader = values.get_value(self._leader_index)
        holding = bool(values.get_value(self._holding_index)[0])
        new, holds = self.leader_update(leader, holding, pose, message,
                                        distance, bearing)
        discrete_state.set_value(self._leader_index, new)
        if holds:
            discrete_state.set_value(self._holding_index, [1.0])
        return leader, holding

    def leader_update(self, leader, holding, pose, message, distance,
                      bearing):
        """(the new leader estimate, whether the approach hands over now)
        from the last estimate `leader` (`_leader_index`'s layout), the
        approach's latch `holding` and the inputs' values."""
        fused = _LOW_PASS
        if self.fusion is not None:
            seen = pose[0:3] + distance * (rotation_z(pose[3]) @ bearing)
            if not leader[0]:
                # A noisy first message can be off by metres per second.
                fused = np.concatenate([seen, np.zeros(3)])
            else:
                fused = np.concatenate(self.fusion.update(
                    leader[6:9], leader[1:4], seen, message[0:3]))
        return self._kernels.unicycle_leader_update(
            leader, message, fused, self.period, self._filter_weight,
            holding, bearing, distance, float(pose[3]), self.desired_bearing)

    def initial_input(self, reference):
        """The inversion's (v, w), scaled into the wheel limits."""
        command = reference["input_reference"][0]
        wheels = np.max(np.abs(self.model.input_matrix @ command))
        limit = self.model.params.wheel_speed_limit
        return command * min(1.0, limit / wheels) if wheels > 0 else command
